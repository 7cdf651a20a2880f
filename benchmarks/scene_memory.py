"""A worker's resident memory as it moves from scene to scene (a sweep over many base tasks).

    python benchmarks/scene_memory.py [--suite libero_spatial --tasks 0,1,2 --image-size 128]

One ``Worker`` runs one full-length episode of each task in turn, as a worker of a sweep does
(its scene cache holds one scene: each new task closes the last scene and builds the next). The
policy is the scripted baseline made to read both images at every query. After each episode it
prints the process's resident memory and its peak so far. A closed scene must be freed before
the next is built: the peak stays near one scene's, whatever the number of tasks. Figures, not
assertions (the test is tests/test_env.py::test_a_closed_scene_is_freed_at_once_and_an_open_one_closes_quietly_at_exit).
"""

from __future__ import annotations

import argparse
import resource
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--tasks", default="0,1,2")
    ap.add_argument("--image-size", type=int, default=128)
    a = ap.parse_args()

    from bench.suites.config import RunConfig
    from bench.suites import plan
    from bench.sim.render import gl_info, setup_gl
    from bench.execution.worker import Worker

    setup_gl()
    gl_info()  # as a worker does before its first scene (it reports its GL implementation)
    cfg = RunConfig(policy="benchmarks.throughput:VisionScripted", suite=a.suite,
                    tasks=tuple(int(t) for t in a.tasks.split(",")), episodes_per_task=1,
                    image_size=a.image_size)
    w = Worker(cfg.policy, cfg.policy_config, cfg.protocol)
    print(f"suite={a.suite} image_size={a.image_size}")
    print("| task | steps | RSS MB after its episode | peak RSS MB so far |")
    print("|---|---|---|---|")
    for spec in plan(cfg):
        row = next(w.iter_batch([(spec, 1)]))
        if row["status"] != "ok":
            raise SystemExit(f"task {spec.task_id}: {row['error']}")
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KB
        print(f"| {spec.task_id} | {row['steps']} | {int(row['rss_mb'])} | {int(peak)} |",
              flush=True)
    w.close()


if __name__ == "__main__":
    main()
