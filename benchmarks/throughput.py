"""Throughput: the standard LIBERO evaluation loop vs this harness, side by side.

    python benchmarks/throughput.py [--scenarios clean_openpi,clean_fastwam,plus,workers,memory]
                                    [--abba]    (more scenarios: plus_task, workers_state,
                                                 workers_one_thread)

The standard loop is what openpi / OpenVLA-OFT / LIBERO-Plus evaluations do: a new env per task
(per variant for LIBERO-Plus), robosuite's hard reset per episode, both cameras rendered at
256x256 on every step. The harness runs the same episode specs through `bench.runner.run`:
scene reuse, soft reset, render on demand. Same policy, episodes and step budget; the policy
reads both camera images at every query, so neither side can skip rendering. Each side runs in
its own process (peak RSS = that process); outcomes (success, steps) are compared per episode, and
the SHA-1 of both camera images at every query is compared too, so "identical" covers the pixels
the policy saw, not only what it did. The standard side uses robosuite's own step (Python OSC
controller); the harness uses `bench.fast_step`, which is bit-identical to it.
The `workers` scenario compares `--workers 1` with `--workers 2` as the executor runs them, each
twice, in the order 1, 2, 2, 1 (a shared machine's speed can drift by 10-20% over minutes; the order cancels
a steady drift). `workers_one_thread` does the same with one render thread per process on both
sides (llvmpipe's threads otherwise let a lone worker use part of the second core), and
`workers_state` with an image-free policy. Before and after each of these rows it measures
the machine's own scaling, two processes against one, on a pure-Python loop and on a
memory-bound copy: work that is not the harness's, so the ceiling of a ratio measured then.
`plus` samples LIBERO-Plus variants across the suite's ten tasks (nearly a scene per variant,
the worst case for scene reuse); `plus_task` samples them from one base task, as a sweep's
worker meets them. `--abba` runs each standard-vs-harness row as standard, harness, harness,
standard for the same reason as the workers rows.
Figures are printed, never asserted: this is a benchmark, not a test.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _vision_scripted():
    from policies.scripted import ScriptedPolicy

    class VisionScripted(ScriptedPolicy):
        """The scripted baseline, made to read both camera images at every query (so neither
        loop can skip rendering) while acting exactly as `scripted` does."""

        name = "vision_scripted"
        needs_images = True

        def reset(self, episode):
            self._key, self._query = (episode.episode_key if episode else ""), 0
            return super().reset(episode)

        def act(self, obs):
            h = hashlib.sha1(obs["agentview_image"].tobytes())
            h.update(obs["wrist_image"].tobytes())
            log = os.environ.get("BENCH_FRAME_LOG")
            if log:  # one file per process (workers are processes)
                with open(os.path.join(log, f"{os.getpid()}.txt"), "a") as f:
                    f.write(f"{self._key} {self._query} {h.hexdigest()}\n")
            self._query += 1
            return super().act(obs)

    return VisionScripted


VisionScripted = _vision_scripted()


def specs_for(scn: dict):
    from bench.suites.config import RunConfig
    from bench.suites import plan

    cfg = RunConfig(**scn["config"])
    return cfg, plan(cfg)


def standard(scn: dict) -> dict:
    """The standard loop: env per task/variant, hard reset per episode, render every step."""
    from bench.sim.env import LiberoEnv
    from bench.execution.episode import run_episode
    from bench.sim.render import setup_gl
    from bench.execution.worker import Worker

    setup_gl()
    cfg, specs = specs_for(scn)
    helper = Worker(cfg.policy, cfg.policy_config, cfg.protocol)  # init states, transforms
    policy = helper.policy
    out, env, env_key = {}, None, None
    t0 = time.perf_counter()
    for spec in specs:
        key = spec.scene if scn["env_per"] == "task" else spec.episode_key
        if key != env_key:
            if env is not None:
                env.close()
            env = LiberoEnv(spec.scene, image_size=spec.image_size, hard_reset=True,
                            render_every_step=True)
            env_key = key
        r = run_episode(env, policy, spec, helper.init_state(spec), helper.perturbations(spec))
        out[spec.episode_key] = (r["success"], r["steps"])
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "outcomes": out, "peak_rss_mb": _peak_self()}


def harness(scn: dict) -> dict:
    from bench.execution.rundir import read_rows
    from bench.execution.runner import ExecOptions, run

    cfg, specs = specs_for(scn)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        run(cfg, ExecOptions(out=d, workers=scn.get("workers", 1), quiet=True,
                             envs_per_worker=scn.get("envs_per_worker", 1)))
        wall = time.perf_counter() - t0
        rows = read_rows(Path(d) / "episodes.csv")
    bad = [r for r in rows if r["status"] != "ok"]
    if bad:
        raise SystemExit(f"harness errors: {bad[0]['error']}")
    rss = [float(r["rss_mb"]) for r in rows]
    return {"wall_s": wall, "outcomes": {r["episode_key"]: (int(r["success"]), int(r["steps"]))
                                         for r in rows},
            "peak_rss_mb": _peak_children(), "cpu_s": _cpu_children(),
            "episode_s": sum(float(r["wall_s"]) for r in rows),
            "rss_first": rss[min(9, len(rss) - 1)],
            "rss_last": rss[-1], "episodes": len(rows)}


def _scaling_row(name: str, ones: list[dict], twos: list[dict]) -> tuple:
    """One row from repeated runs of each side, which ran in the order 1, 2, 2, 1: VM speed drifts
    over minutes, and this order cancels a steady drift. Rates come from the runs' summed walls."""

    def side(runs: list[dict], workers: int, where: str) -> str:
        n = sum(len(r["outcomes"]) for r in runs)
        wall = sum(r["wall_s"] for r in runs)
        each = ", ".join(f"{_eph(r):.0f}" for r in runs)
        cpu = sum(r["cpu_s"] for r in runs)
        # a row's wall_s runs from reset to the last step; the rest of the workers' wall is
        # start-up, scene builds, hand-offs and the tail where one worker waits for the other
        share = sum(r["episode_s"] for r in runs) / (workers * wall)
        return (f"--workers {workers}: {3600 * n / wall:.0f} ep/h (runs: {each}; "
                f"{cpu / wall:.2f} cores busy; {100 * share:.0f}% of {where} wall in episodes)")

    ratio = sum(r["wall_s"] for r in ones) / sum(r["wall_s"] for r in twos)
    first = ones[0]
    verdicts = {same(first, r) for r in ones[1:] + twos}
    return (name, side(ones, 1, "the worker's"), side(twos, 2, "the workers'"), ratio,
            "; ".join(sorted(verdicts)),
            f"{max(r['peak_rss_mb'] for r in ones):.0f} / "
            f"{max(r['peak_rss_mb'] for r in twos):.0f}")


def _eph(run: dict) -> float:
    """Episodes per hour of one run."""
    return 3600 * len(run["outcomes"]) / run["wall_s"]


def _rate(label: str, runs: list[dict]) -> str:
    n = sum(len(r["outcomes"]) for r in runs)
    out = f"{label}: {3600 * n / sum(r['wall_s'] for r in runs):.0f} ep/h"
    if len(runs) > 1:
        out += " (runs: " + ", ".join(f"{_eph(r):.0f}" for r in runs) + ")"
    return out


def _burn(kind: str) -> float:
    """Seconds for a fixed piece of work: a pure-Python loop ("cpu"), or copying a 64 MB array
    back and forth ("memory", bound by the memory bus the two cores share)."""
    t0 = time.perf_counter()
    if kind == "cpu":
        x = 0
        for i in range(30_000_000):
            x += i * i % 7
    else:
        import numpy as np

        a = np.ones(8 * 2**20)
        b = np.empty_like(a)
        for _ in range(60):
            np.copyto(b, a)
            b += 1.0
    return time.perf_counter() - t0


def machine_scaling() -> str:
    """What two processes get out of this machine against one, for work that is not the
    harness's: the ceiling of any `--workers 2` ratio measured now. On a VM it moves with the
    host's load (steal, a memory bus shared with other guests)."""
    import multiprocessing as mp

    out = []
    ctx = mp.get_context("spawn")
    for kind in ("cpu", "memory"):
        with ctx.Pool(1) as pool:
            one = pool.map(_burn, [kind])[0]
        with ctx.Pool(2) as pool:
            two = max(pool.map(_burn, [kind, kind]))
        out.append(f"{kind} {2 * one / two:.2f}x")
    return ", ".join(out)


def _peak_self() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _peak_children() -> float:
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024


def scenarios(policy: str, steps: int, episodes: int, sweep: int = 6) -> dict:
    steps = steps or None  # 0: the protocol's own step limits
    base = {"policy": policy, "suite": "libero_spatial", "tasks": (0, 1),
            "episodes_per_task": episodes, "max_steps": steps, "image_size": 256}
    plus_extra = {"task_suites": "libero_spatial", "dimensions": "camera,robot,language,noise,layout",
                  "sample": 10}
    return {
        "clean_openpi": {"config": {**base, "protocol": "openpi"}, "env_per": "task"},
        # the scripted policy's chunk is 5 by default; the fastwam protocol replans every 10
        # steps only if the policy returns chunks of at least 10 (as the WAMs do)
        "clean_fastwam": {"config": {**base, "protocol": "fastwam", "policy_config": {"chunk": 10}},
                          "env_per": "task"},
        # stratified over the suite's ten tasks: 10 variants need 7 scenes, the worst case for
        # scene reuse (the full sweep of these dimensions builds 187 scenes for 1,852 variants)
        "plus": {"config": {"policy": policy, "suite": "libero_plus", "max_steps": steps,
                            "image_size": 256, "extra": plus_extra}, "env_per": "variant"},
        # the same five dimensions drawn from one base task (--tasks 1), as a sweep's worker
        # meets them: scene affinity runs a scene's variants back to back, so the harness builds
        # 3 scenes for 10 variants (the full sweep: 1 per 9.9); the standard loop still builds 10.
        # Measured, it gives the same ratio as `plus`: episodes of ~150-220 steps dwarf a 2 s
        # build, so the ratio is set by rendering every step vs every replan
        "plus_task": {"config": {"policy": policy, "suite": "libero_plus", "max_steps": steps,
                                 "image_size": 256, "tasks": (1,), "extra": plus_extra},
                      "env_per": "variant"},
        # sized like a (short) sweep: each worker's start-up (spawn, imports, building each of
        # its scenes once) and the last episode's tail are per-run costs that a 20,000-episode
        # sweep amortises; at 3 episodes per task they took 20% of the two workers' wall time,
        # at 6 per task 8%
        "workers": {"config": {**base, "tasks": (0, 1, 2, 3), "episodes_per_task": sweep,
                               "image_size": 128}},
        # the same sweep with the image-free scripted policy: physics-bound, so the scaling of
        # the executor itself shows (llvmpipe's own threads do not already use the second core)
        "workers_state": {"config": {**base, "policy": "scripted", "tasks": (0, 1, 2, 3),
                                     "episodes_per_task": sweep, "image_size": 128}},
        # the `workers` sweep with one render thread per process on both sides (LP_NUM_THREADS=0):
        # with one worker llvmpipe rasterizes on threads that already keep part of the second
        # core busy, which caps `workers` near 2 / (cores busy); here only the number of workers
        # differs, so this is the executor's own scaling
        "workers_one_thread": {"config": {**base, "tasks": (0, 1, 2, 3),
                                          "episodes_per_task": sweep, "image_size": 128}},
        "memory": {"config": {**base, "tasks": (0,), "episodes_per_task": 50,
                              "seeds": (42, 43, 44, 45), "max_steps": 10, "wait_steps": 1,
                              "image_size": 64}},
    }


def child(mode: str, scn: dict, env: dict | None = None) -> dict:
    cmd = [sys.executable, __file__, "--child", mode, "--spec", json.dumps(scn)]
    with tempfile.TemporaryDirectory() as log:
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT,
                           env={**os.environ, **(env or {}), "BENCH_FRAME_LOG": log})
        if p.returncode != 0:
            raise SystemExit(f"{mode} failed:\n{p.stderr[-3000:]}")
        frames = {}
        for f in Path(log).iterdir():
            for line in f.read_text().splitlines():
                key, query, digest = line.split()
                frames[(key, int(query))] = digest
    res = json.loads(p.stdout.strip().splitlines()[-1])
    res["frames"] = frames
    return res


def same(a: dict, b: dict) -> str:
    """'yes' when outcomes and every query's frames match, else what differs."""
    out = "yes" if a["outcomes"] == b["outcomes"] else "NO (outcomes)"
    if a["frames"] != b["frames"]:
        n = sum(a["frames"].get(k) != v for k, v in b["frames"].items())
        out += f"; NO (frames differ at {n} of {len(b['frames'])} queries)"
    if out != "yes":
        return out
    return f"yes, {len(b['frames'])} queries" if b["frames"] else "yes (the policy reads no images)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenarios", default="clean_openpi,clean_fastwam,plus,workers,memory")
    ap.add_argument("--policy", default="benchmarks.throughput:VisionScripted",
                    help="must read both images at each query")
    ap.add_argument("--max-steps", type=int, default=0, help="0: the protocol's limits")
    ap.add_argument("--episodes", type=int, default=3, help="per task")
    ap.add_argument("--scaling-episodes", type=int, default=6,
                    help="per task (4 tasks) in the workers* scenarios; longer sweeps amortise "
                         "each worker's start-up and the last episode's tail")
    ap.add_argument("--abba", action="store_true",
                    help="run the standard loop and the harness twice each, in the order "
                         "standard, harness, harness, standard (cancels a steady drift in the "
                         "machine's speed; doubles the time)")
    ap.add_argument("--child")
    ap.add_argument("--spec")
    a = ap.parse_args()
    if a.child:
        scn = json.loads(a.spec)
        for k in ("tasks", "seeds"):
            if k in scn["config"]:
                scn["config"][k] = tuple(scn["config"][k])
        res = standard(scn) if a.child == "standard" else harness(scn)
        res["outcomes"] = {k: list(v) for k, v in res["outcomes"].items()}
        print(json.dumps(res))
        return
    table, notes = [], []
    all_scn = scenarios(a.policy, a.max_steps, a.episodes, a.scaling_episodes)
    unknown = [n for n in a.scenarios.split(",") if n not in all_scn]
    if unknown:
        raise SystemExit(f"unknown scenario {unknown[0]!r}; choose from {', '.join(all_scn)}")
    for name in a.scenarios.split(","):
        scn = all_scn[name]
        if name in ("workers", "workers_state", "workers_one_thread"):
            # ABBA: 1, 2, 2, 1 workers, so that a drift in the VM's speed over the minutes this
            # takes does not favour either side
            env = {"LP_NUM_THREADS": "0"} if name == "workers_one_thread" else None
            runs: dict[int, list] = {1: [], 2: []}
            scaling = [machine_scaling()]
            for w in (1, 2, 2, 1):
                r = child("harness", {**scn, "workers": w}, env)
                runs[w].append(r)
                print(f"  {name} --workers {w}: {_eph(r):.0f} ep/h",
                      file=sys.stderr, flush=True)
            scaling.append(machine_scaling())
            table.append(_scaling_row(name, runs[1], runs[2]))
            notes.append(f"{name}: the machine's own scaling, 2 processes vs 1, before the row: "
                         f"{scaling[0]}; after it: {scaling[1]}")
        elif name == "memory":
            h = child("harness", scn)
            table.append((name, f"{h['episodes']} episodes", f"RSS after ep 10: "
                          f"{h['rss_first']:.0f} MB, after ep {h['episodes']}: {h['rss_last']:.0f} MB",
                          h["rss_last"] - h["rss_first"], "n/a", f"{h['peak_rss_mb']:.0f}"))
        else:
            # standard, harness (and with --abba harness, standard again), rated by summed walls
            order = ("standard", "harness", "harness", "standard") if a.abba else \
                ("standard", "harness")
            runs = {"standard": [], "harness": []}
            for mode in order:
                r = child(mode, scn)
                runs[mode].append(r)
                print(f"  {name} {mode}: {_eph(r):.0f} ep/h",
                      file=sys.stderr, flush=True)
            s, h = runs["standard"], runs["harness"]
            verdicts = {same(s[0], r) for r in s[1:] + h}
            table.append((name, _rate("standard", s), _rate("harness", h),
                          sum(r["wall_s"] for r in s) / sum(r["wall_s"] for r in h),
                          "; ".join(sorted(verdicts)),
                          f"{max(r['peak_rss_mb'] for r in s):.0f} / "
                          f"{max(r['peak_rss_mb'] for r in h):.0f}"))
        print(f"{name}: {table[-1]}", file=sys.stderr, flush=True)
    print(f"\npolicy={a.policy} max_steps={a.max_steps} episodes/task={a.episodes} "
          f"cpus={os.cpu_count()} renderer={os.environ.get('MUJOCO_GL', 'auto')}")
    print("| scenario | baseline | harness | ratio (or MB growth) | identical outcomes and frames "
          "| peak RSS MB |")
    print("|---|---|---|---|---|---|")
    for row in table:
        print(f"| {row[0]} | {row[1]} | {row[2]} | {row[3]:.2f} | {row[4]} | {row[5]} |")
    for note in notes:
        print(f"\n{note}")


if __name__ == "__main__":
    main()
