"""The cost of the side outputs: per-step traces (on by default) and rerun recordings.

    python benchmarks/side_outputs.py [--episodes 3] [--tasks 0,1] [--rounds 1]
                                      [--policy benchmarks.throughput:VisionScripted]
                                      [--no-rerun] [--traces-only]

The same episode specs (libero_spatial tasks 0-1 x 3 episodes, the openpi protocol: replan 5,
256x256 images, the scripted baseline made to read both images at every query, as
throughput.py's clean_openpi row) run through the harness three ways: ``--no-traces`` (off),
the default (traces), and ``--record rerun`` (traces and a recording). The runs go in the
order off, traces, rerun, rerun, traces, off (each pair ABBA: a machine's speed drifts over
minutes, and the order cancels a steady drift); each way is rated by its runs' summed walls
(start to end of ``run``, scene builds and the writes included), by the rows' own ``wall_s``
summed (reset to last step: what the episode loop itself costs), and by the worker process's
CPU seconds (start to exit, imports and writes included), which other load on a shared
machine moves far less than a wall. Outcomes (success,
steps) must be the same every way. A wall ratio measured this way still moves by a few percent
with a shared machine's load, so the trace's own cost is also measured directly: collecting a
real episode's steps into ``bench.sim.traces.EpisodeLog`` and writing its npz (compress,
fsync, rename), timed on the longest episode of the run, against that episode's ``wall_s``.
The goal predicates, evaluated in every way (they fill the rows' goal columns), are timed per
step beside a step.
Figures are printed, never asserted: this is a benchmark, not a test.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

WAYS = {"off": {"traces": False}, "traces": {"traces": True},
        "rerun": {"traces": True, "record": "rerun"}}


def one_run(cfg, way: str, keep: Path) -> dict:
    from bench.execution.rundir import read_rows
    from bench.execution.runner import ExecOptions, run

    out = Path(tempfile.mkdtemp(prefix=f"side-{way}-", dir=keep))
    c0 = _cpu_children()
    t0 = time.perf_counter()
    run(cfg, ExecOptions(out=str(out), quiet=True, **WAYS[way]))
    wall = time.perf_counter() - t0
    cpu = _cpu_children() - c0  # the worker's, start to exit
    rows = read_rows(out / "episodes.csv")
    bad = [r for r in rows if r["status"] != "ok" or r["flags"]]
    if bad:
        raise SystemExit(f"{way}: {bad[0]['episode_key']}: {bad[0]['error'] or bad[0]['flags']}")
    sizes = {sub: [f.stat().st_size for f in (out / sub).glob(f"*.{ext}")]
             for sub, ext in (("traces", "npz"), ("recordings", "rrd"))}
    return {"way": way, "out": out, "wall_s": wall, "cpu_s": cpu, "rows": rows,
            "episode_s": sum(float(r["wall_s"]) for r in rows),
            "outcomes": {r["episode_key"]: (r["success"], r["steps"]) for r in rows},
            "sizes": sizes}


def recorded_frames(rrd: Path) -> dict[int, dict]:
    """The camera images of a recording, decoded: {step: {camera: RGB}}."""
    import cv2
    import numpy as np
    from rerun.chunk import RrdReader

    out: dict[int, dict] = {}
    for c in RrdReader(str(rrd)).stream():
        if c.entity_path.startswith("/camera/") and not c.is_static:
            rb = c.to_record_batch()
            blob = next(n for n in rb.schema.names if n.endswith(":blob"))
            for step, b in zip(rb.column("step").to_pylist(), rb.column(blob).to_pylist()):
                img = cv2.imdecode(np.frombuffer(bytes(b[0]), np.uint8), cv2.IMREAD_COLOR)
                out.setdefault(step, {})[c.entity_path.rsplit("/", 1)[1]] = img[:, :, ::-1]
    return out


def _cpu_children() -> float:
    """CPU seconds of this process's finished children (the run's worker): unlike the wall, it
    barely moves with what else the machine runs."""
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def trace_cost(cfg, run_dir: Path, rows: list[dict], recording: Path | None = None) -> dict:
    """Collect and write the longest episode's trace again, from its own trace, timed: what
    traces add to an episode (with ``recording``, a recordings/ dir of the same episodes: the
    trace and the recording, its camera images fed back at each query). Its wall_s (the
    row's) is the episode it is compared with."""
    import numpy as np

    from bench.sim import traces
    from bench.suites import plan

    r = max(rows, key=lambda r: float(r["wall_s"]))
    t = traces.load(run_dir, r["episode_key"])
    spec = next(s for s in plan(cfg) if s.episode_key == r["episode_key"])
    frames = recorded_frames(recording / f"{r['episode_key']}.rrd") if recording else {}

    def states(i):
        return {"eef_pos": t.eef_pos[i], "eef_quat": t.eef_quat[i],
                "gripper_qpos": t.gripper_qpos[i], "joint_pos": t.joint_pos[i]}

    queries = dict(zip(t.query_step.tolist(), range(len(t.query_step))))
    with tempfile.TemporaryDirectory() as d:
        best = None
        for _ in range(5):
            t0 = time.perf_counter()
            log = traces.EpisodeLog(spec, Path(d) / "traces",
                                    Path(d) / "recordings" if recording else None)
            log.start(states(0), t.goal_names, t.goal[0])
            for i in range(len(t.action)):
                if i in queries:
                    log.latency(0.0)
                    log.query(i, t.chunk(queries[i]), frames.get(i))
                log.step(t.action[i], states(i + 1), bool(t.done[i]), t.goal[i + 1])
            t1 = time.perf_counter()
            lost = log.close({"success": t.success, "end_reason": t.end_reason})
            t2 = time.perf_counter()
            assert not lost, lost
            cost = (t1 - t0, t2 - t1)
            best = cost if best is None or sum(cost) < sum(best) else best
    return {"collect_ms": 1e3 * best[0], "write_ms": 1e3 * best[1],
            "episode_s": float(r["wall_s"]), "steps": len(t.action), "frames": len(frames),
            "bytes": (run_dir / "traces" / f"{r['episode_key']}.npz").stat().st_size}


def predicate_cost(cfg) -> str:
    """Microseconds per step of the goal predicates (all evaluated, as for the rows' goal
    columns), beside the step's own cost, on the first spec's scene."""
    import numpy as np

    from bench.execution.worker import Worker
    from bench.sim.env import LiberoEnv
    from bench.sim.render import setup_gl
    from bench.sim.traces import GoalProbe
    from bench.suites import plan

    setup_gl()
    spec = plan(cfg)[0]
    helper = Worker("noop", {}, cfg.protocol)
    env = LiberoEnv(spec.scene, image_size=spec.image_size)
    try:
        env.reset(spec.seed, {"init_state": helper.init_state(spec)})
        probe = GoalProbe(env)
        action = np.array([0.3, 0, 0, 0, 0, 0, -1.0])
        t0 = time.perf_counter()
        for _ in range(50):
            env.step(action)
        step = (time.perf_counter() - t0) / 50
        t0 = time.perf_counter()
        for _ in range(2000):
            probe()
        pred = (time.perf_counter() - t0) / 2000
    finally:
        env.close()
    return (f"goal predicates ({len(probe.names)} on {spec.task_suite} task {spec.task_id}): "
            f"{1e6 * pred:.0f} us a step, beside a step of {1e3 * step:.1f} ms "
            f"({100 * pred / step:.2f}%; in every way above, the rows' goal columns)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", default="benchmarks.throughput:VisionScripted")
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--tasks", default="0,1")
    ap.add_argument("--episodes", type=int, default=3, help="per task")
    ap.add_argument("--rounds", type=int, default=1, help="repeat the six-run order")
    ap.add_argument("--image-size", type=int, default=256)
    ap.add_argument("--no-rerun", action="store_true", help="off and traces only (ABBA)")
    a = ap.parse_args()

    from bench.api import config

    cfg = config(a.policy, a.suite, tasks=a.tasks, episodes_per_task=a.episodes,
                 protocol="openpi", image_size=a.image_size)
    order = ["off", "traces"] if a.no_rerun else ["off", "traces", "rerun"]
    order = (order + order[::-1]) * a.rounds
    keep = Path(tempfile.mkdtemp(prefix="side-outputs-"))
    t_all = time.perf_counter()
    runs = []
    for way in order:
        r = one_run(cfg, way, keep)
        runs.append(r)
        print(f"  {way:7s} {3600 * len(r['rows']) / r['wall_s']:6.0f} ep/h "
              f"(wall {r['wall_s']:.1f} s, episodes {r['episode_s']:.1f} s, worker CPU "
              f"{r['cpu_s']:.1f} s)", flush=True)
    first = runs[0]["outcomes"]
    same = all(r["outcomes"] == first for r in runs)
    n = len(first)
    print(f"\n{a.policy} on {a.suite} tasks {a.tasks} x {a.episodes} episodes ({n} a run), "
          f"openpi protocol (replan 5), {a.image_size} px; order {', '.join(order)}; "
          f"{time.perf_counter() - t_all:.0f} s in all")
    base = None
    for way in dict.fromkeys(order):
        rs = [r for r in runs if r["way"] == way]
        wall = sum(r["wall_s"] for r in rs)
        eps = sum(r["episode_s"] for r in rs)
        cpu = sum(r["cpu_s"] for r in rs)
        each = ", ".join(f"{3600 * len(r['rows']) / r['wall_s']:.0f}" for r in rs)
        line = (f"{way:7s}: {3600 * n * len(rs) / wall:.0f} ep/h (runs: {each}); rows' "
                f"wall_s {eps / (n * len(rs)):.2f} s, worker CPU {cpu / (n * len(rs)):.2f} s "
                "an episode")
        if base is None:
            base = (wall, eps, cpu)
        else:
            line += (f"; overhead {100 * (wall / base[0] - 1):+.1f}% of the wall, "
                     f"{100 * (eps / base[1] - 1):+.1f}% of the episodes' wall_s, "
                     f"{100 * (cpu / base[2] - 1):+.1f}% of the worker CPU")
        sizes = {k: v for k, v in rs[0]["sizes"].items() if v}
        for sub, v in sizes.items():
            line += f"; {sub} {sum(v) / len(v) / 1024:.0f} KB an episode"
        print(line)
    print(f"outcomes (success, steps) the same in every run: {'yes' if same else 'NO'}")
    tr = next(r for r in runs if r["way"] == "traces")
    c = trace_cost(cfg, tr["out"], tr["rows"])
    total = c["collect_ms"] + c["write_ms"]
    print(f"trace of the longest episode ({c['steps']} steps, {c['bytes'] / 1024:.0f} KB): "
          f"collect {c['collect_ms']:.1f} ms + write {c['write_ms']:.1f} ms = {total:.1f} ms, "
          f"{100 * total / 1e3 / c['episode_s']:.2f}% of its wall_s {c['episode_s']:.2f} s")
    rec = [r for r in runs if r["way"] == "rerun"]
    if rec:
        c = trace_cost(cfg, rec[0]["out"], rec[0]["rows"], rec[0]["out"] / "recordings")
        total = c["collect_ms"] + c["write_ms"]
        print(f"trace and recording of the longest episode ({c['steps']} steps, "
              f"{c['frames']} queries' images): collect {c['collect_ms']:.1f} ms (JPEG "
              f"included) + write {c['write_ms']:.1f} ms = {total:.1f} ms, "
              f"{100 * total / 1e3 / c['episode_s']:.2f}% of its wall_s {c['episode_s']:.2f} s")
    print(predicate_cost(cfg))
    import shutil

    shutil.rmtree(keep, ignore_errors=True)


if __name__ == "__main__":
    if os.environ.get("MUJOCO_GL") is None:
        from bench.sim.render import setup_gl

        setup_gl()
    main()
