"""What every executor shares: its options, the summary and progress line, and the scheduling of
specs onto workers with retries, so the local and the Ray executor give the same rows.

Non-obvious behaviours:
- Specs are grouped by scene and a worker keeps to one scene while it has specs (it reuses its
  built scene); a worker with none left takes a scene no other worker holds, then shares the
  largest.
- An errored attempt is retried up to ``retries`` times: it goes to attempts.csv and back to the
  front of the queue (alone, if it failed in a batch of several, so that one episode that
  crashes its worker or its batched policy call does not take the same batch-mates down on every
  attempt); episodes.csv gets one row per key: the ok row, or the last error.
- The run dir is the only writer: every row goes through ``record``.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import sys
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from bench.core.spec import EpisodeSpec
    from bench.execution.rundir import RunDir
    from bench.suites.config import RunConfig


@dataclasses.dataclass
class ExecOptions:
    """How to run (not what): never part of the manifest config, free to change on resume."""

    out: str
    workers: int = 1
    retries: int = 2
    episode_timeout: float = 3600.0
    video: bool = False
    #: one per-step trace per episode, traces/<episode_key>.npz (docs/traces.md)
    traces: bool = True
    #: "rerun": one rerun recording per episode, recordings/<episode_key>.rrd
    record: str | None = None
    retry_errors: bool = False
    hard_reset: bool = False
    render_every_step: bool = False
    command: tuple = ()
    quiet: bool = False
    executor: str = "local"
    ray_address: str | None = None
    ray_policy_actors: int = 0
    envs_per_worker: int = 1
    shard: tuple[int, int] | None = None  # (index, count): this run does plan[i::n]
    #: the run's flags as a run file (the manifest keeps it: `bench run --config manifest.json`)
    run_file: dict | None = None

    def __post_init__(self):
        from bench.core.errors import BenchError

        if self.record not in (None, "rerun"):
            raise BenchError(f"--record must be rerun (or left out), got {self.record!r}")
        if self.record == "rerun":
            import importlib.util

            if importlib.util.find_spec("rerun") is None:
                raise BenchError("--record rerun needs rerun-sdk, which is not installed: "
                                 "pip install rerun-sdk (bash scripts/install.sh installs it)")


@dataclasses.dataclass
class Summary:
    planned: int
    skipped: int
    ran: int = 0
    ok: int = 0
    successes: int = 0
    errors: int = 0
    error_reasons: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    wall_s: float = 0.0

    def line(self) -> str:
        rate = f"{self.successes / self.ok:.1%}" if self.ok else "n/a"
        reasons = "; ".join(f"{r} x{n}" for r, n in self.error_reasons.most_common(5))
        return (f"done: {self.ran} episodes run ({self.skipped} already finished of "
                f"{self.planned} planned), success {rate} over {self.ok} ok episodes, "
                f"{self.errors} errored for good" + (f" ({reasons})" if reasons else "")
                + f", {self.wall_s:.0f} s")


class Progress:
    def __init__(self, total: int, quiet: bool = False):
        self.total, self.done, self.succ, self.ok, self.err = total, 0, 0, 0, 0
        self.t0, self.quiet = time.time(), quiet

    def update(self, row: dict) -> None:
        self.done += 1
        if row["status"] == "ok":
            self.ok += 1
            self.succ += int(row["success"])
        else:
            self.err += 1
        if self.quiet:
            return
        el = max(time.time() - self.t0, 1e-9)
        epm = self.done / el * 60
        eta = (self.total - self.done) / (self.done / el)
        rate = f"{self.succ / self.ok:.1%}" if self.ok else "n/a"
        outcome = row["status"] if row["status"] != "ok" else (
            "success" if int(row["success"]) else "failure")
        print(f"[{self.done}/{self.total}] success {rate} errors {self.err} | {epm:.1f} ep/min | "
              f"ETA {_hms(eta)} | {row['task_suite']} task {row['task_id']} init "
              f"{row['init_state']} seed {row['seed']}: {outcome}", file=sys.stderr, flush=True)


def _hms(s: float) -> str:
    s = int(s)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Executor:
    """Runs specs on workers of some kind; subclasses start the workers and move specs and rows
    (``run``), and say which scenes the other workers hold (``busy_scenes``)."""

    def __init__(self, cfg: RunConfig, opts: ExecOptions, rd: RunDir, summary: Summary,
                 backend: str):
        self.cfg, self.opts, self.rd, self.summary = cfg, opts, rd, summary
        self.backend = backend
        self.args = self.worker_args()
        self.gpus = self.spread_gpus()  # the GPUs workers are spread over (none: as they are)
        self.next_wid = 0
        self.last_loss = ""  # why the last worker was lost, for the error once none is left
        self.groups: collections.OrderedDict[str, collections.deque] = collections.OrderedDict()
        self.attempts: collections.Counter = collections.Counter()
        #: episodes whose last attempt failed in a batch of several: retried alone
        self.solo: set[str] = set()
        self.batch_size: dict[str, int] = {}
        self.k = self.envs_per_worker()

    def worker_args(self) -> dict:
        """What every worker (a process or a Ray actor) is started with."""
        cfg, opts = self.cfg, self.opts
        args = {"policy": cfg.policy, "policy_config": cfg.policy_config,
                "parent_pid": os.getpid(),
                "protocol": cfg.protocol, "hard_reset": opts.hard_reset,
                "render_every_step": opts.render_every_step,
                # absolute: a Ray actor does not share the driver's working directory
                "video_dir": str((self.rd.path / "videos").resolve()) if opts.video else None,
                "traces_dir": str((self.rd.path / "traces").resolve()) if opts.traces else None,
                "record_dir": (str((self.rd.path / "recordings").resolve())
                               if opts.record == "rerun" else None),
                "env": {k: os.environ[k] for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM",
                                                   "LIBERO_CONFIG_PATH") if k in os.environ}}
        if opts.workers > 1 and "LP_NUM_THREADS" not in os.environ:
            # Mesa's CPU renderer (llvmpipe) starts a thread per core in every process; with
            # several workers they only contend, so each renders on one thread.
            args["env"]["LP_NUM_THREADS"] = "1"
        return args

    def spread_gpus(self) -> list[str]:
        """The GPUs this executor gives its workers one each; none here (Ray places its actors
        itself)."""
        return []

    def envs_per_worker(self) -> int:
        k = max(1, self.opts.envs_per_worker)
        if k > 1:
            from policies import policy_class

            if not policy_class(self.cfg.policy).batched:
                print(f"warning: policy {self.cfg.policy!r} does not accept a batch; "
                      "--envs-per-worker falls back to 1", file=sys.stderr)
                return 1
        return k

    def queue(self, todo: list[EpisodeSpec]) -> None:
        """Group the specs by scene (in plan order) and start the progress line."""
        self.groups = collections.OrderedDict()
        for s in todo:
            self.groups.setdefault(s.scene, collections.deque()).append(s)
        self.progress = Progress(len(todo), self.opts.quiet)

    def put_back(self, spec: EpisodeSpec) -> None:
        """A spec to run next: at the front of its scene's queue, that scene first."""
        self.groups.setdefault(spec.scene, collections.deque()).appendleft(spec)
        self.groups.move_to_end(spec.scene, last=False)

    def busy_scenes(self, w: dict) -> set:
        """The scenes the workers other than ``w`` hold."""
        raise NotImplementedError

    def next_spec(self, w: dict):
        if w["scene"] in self.groups and self.groups[w["scene"]]:
            return self.groups[w["scene"]].popleft()
        busy = self.busy_scenes(w)
        for scene, dq in list(self.groups.items()):
            if not dq:
                del self.groups[scene]
                continue
            if scene not in busy:
                w["scene"] = scene
                return dq.popleft()
        for scene, dq in self.groups.items():  # all scenes taken: share the largest
            if dq:
                w["scene"] = scene
                return dq.popleft()
        return None

    def take_batch(self, w: dict) -> list[EpisodeSpec]:
        """Up to ``envs_per_worker`` specs for one worker, all from one scene; an episode being
        retried after a failed batch goes alone."""
        batch: list[EpisodeSpec] = []
        while len(batch) < self.k:
            spec = self.next_spec(w)
            if spec is None:
                break
            if batch and spec.episode_key in self.solo:  # next time, on its own
                self.groups.setdefault(spec.scene, collections.deque()).appendleft(spec)
                break
            self.attempts[spec.episode_key] += 1
            batch.append(spec)
            if spec.episode_key in self.solo or not self.groups.get(spec.scene):
                break
        for s in batch:
            self.batch_size[s.episode_key] = len(batch)
        return batch

    def deadline(self, n: int) -> float:
        """The watchdog's limit for a batch of ``n`` lockstep episodes: they step one after
        another, so ``--episode-timeout`` per episode in it."""
        return self.opts.episode_timeout * max(1, n)

    def timeout_reason(self, n: int) -> str:
        if n <= 1:
            return f"timeout: episode exceeded {self.opts.episode_timeout:g} s (watchdog)"
        return (f"timeout: a batch of {n} lockstep episodes exceeded {self.deadline(n):g} s "
                f"({self.opts.episode_timeout:g} s per episode, watchdog)")

    def record(self, spec: EpisodeSpec, row: dict) -> int:
        """Write a finished attempt; return 1 when the key is settled, 0 when it is retried."""
        if row["status"] != "ok" and self.attempts[spec.episode_key] <= self.opts.retries:
            if self.batch_size.get(spec.episode_key, 1) > 1:
                self.solo.add(spec.episode_key)
            self.rd.append_attempt(row)
            self.put_back(spec)
            return 0
        self.rd.append(row)
        self.summary.ran += 1
        if row["status"] == "ok":
            self.summary.ok += 1
            self.summary.successes += int(row["success"])
        else:
            self.summary.errors += 1
            self.summary.error_reasons[row["error"].split(":")[0]] += 1
        self.progress.update(row)
        return 1

    def infra_error(self, spec: EpisodeSpec, reason: str, wid: int, since: float) -> int:
        """Record an episode lost with its worker (died, hung); returns as ``record`` does."""
        from bench.execution.worker import base_row, finished_at

        row = base_row(spec)
        row.update(status="error", error=reason, end_reason="error",
                   attempt=self.attempts[spec.episode_key],
                   protocol=self.cfg.protocol, worker=wid, success="", steps="",
                   wall_s=round(time.time() - since, 3), finished_at=finished_at())
        return self.record(spec, row)
