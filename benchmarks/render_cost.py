"""What one observation's two camera renders cost, by image size, and what the scene holds.

    python benchmarks/render_cost.py [--suite libero_spatial --task 0 --sizes 32,128,256 --n 20]

Builds one LIBERO scene per size, resets it to the task's first init state, and times
``LiberoEnv._render_raw`` (agentview + wrist, as the harness renders them for a policy query):
wall and process CPU time per call. It also prints the triangle count of the mesh geoms that the
cameras draw, and the renderer's multisampling and reflection settings, which is where the time
goes on a CPU renderer (Mesa llvmpipe): per triangle, not per pixel. Run it once as is and once
with ``LP_NUM_THREADS=0`` to see what llvmpipe's rasterizer threads buy a lone process.
Figures are printed, never asserted.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--sizes", default="32,128,256")
    ap.add_argument("--n", type=int, default=20, help="timed renders per size")
    a = ap.parse_args()

    import mujoco

    from bench.sim.env import LiberoEnv
    from bench.sim.render import setup_gl
    from bench.sim.libero import load_init_states, suite_tasks

    backend = setup_gl()
    t = suite_tasks(a.suite)[a.task]
    init = load_init_states(t.init_states_file)
    print(f"{a.suite} task {a.task}, renderer {backend}, "
          f"LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'unset')}, cpus={os.cpu_count()}")
    for i, size in enumerate(int(s) for s in a.sizes.split(",")):
        env = LiberoEnv(t.bddl_file, image_size=size)
        env.reset(seed=0, options={"init_state": init[0]})
        env._render_raw()  # warm (and creates the render context)
        if i == 0:  # the scene is the same at every size
            m = env.sim.model._model
            rc = env.sim._render_context_offscreen
            shown = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
                     and rc.vopt.geomgroup[m.geom_group[g]] and m.geom_rgba[g][3] > 0]
            faces = sorted((int(m.mesh_facenum[m.geom_dataid[g]]), m.geom(g).name) for g in shown)
            print(f"mesh geoms drawn: {len(shown)}, triangles: {sum(f for f, _ in faces)} "
                  f"(largest: {', '.join(f'{n} {f}' for f, n in faces[::-1][:3])}); "
                  f"multisampling x{rc.con.offSamples}, reflection "
                  f"{'on' if rc.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] else 'off'}")
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(a.n):
            env._render_raw()
        wall, cpu = (time.perf_counter() - t0) / a.n, (time.process_time() - c0) / a.n
        print(f"{size}x{size}: both cameras {1000 * wall:.0f} ms wall, {1000 * cpu:.0f} ms CPU")
        env.close()


if __name__ == "__main__":
    main()
