"""Plan, resume, execute on local worker processes, and write every row through one writer.

Non-obvious behaviours:
- Workers are spawned (not forked) and pull one spec at a time; the parent knows which episode
  each worker holds, so a worker that dies or hangs past ``episode_timeout`` is killed, the episode
  gets an error row (or a retry) and a fresh worker takes its place.
- An errored attempt is retried up to ``retries`` times; the failed attempts go to attempts.csv,
  and episodes.csv gets one row per key: the ok row, or the last error.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import multiprocessing as mp
import multiprocessing.connection as mp_connection
import os
import sys
import time
from pathlib import Path

from bench.core.errors import BenchError, Interrupted
from bench.core.config import RunConfig
from bench.suites.libero import plan
from bench.execution.rundir import RunDir
from bench.core.provenance import versions
from bench.core.spec import EpisodeSpec


@dataclasses.dataclass
class ExecOptions:
    """How to run (not what): never part of the manifest config, free to change on resume."""

    out: str
    workers: int = 1
    retries: int = 2
    episode_timeout: float = 3600.0
    video: bool = False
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
        print(f"[{self.done}/{self.total}] success {rate} errors {self.err} | {epm:.1f} ep/min | "
              f"ETA {_hms(eta)} | {row['task_suite']} task {row['task_id']} init {row['init_state']}"
              f" seed {row['seed']}: {row['status'] if row['status'] != 'ok' else ('success' if int(row['success']) else 'failure')}",
              file=sys.stderr, flush=True)


def _hms(s: float) -> str:
    s = int(s)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def input_fingerprint(cfg: RunConfig) -> dict:
    """The content of input files the config names by path only, so a resume (or another
    shard's machine) cannot change it silently: --classification sets the difficulty levels
    rows carry (not their keys); --liberoplus-assets DIR holds the scenes, textures and meshes
    the light, background and add variants are built from (call after plan(cfg), which reads
    them)."""
    out = {}
    path = cfg.extra.get("classification")
    if path:
        try:
            out["classification_sha256"] = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        except OSError as e:
            raise BenchError(f"--classification {path} cannot be read ({e.strerror})") from None
    if cfg.extra.get("liberoplus_assets"):
        from bench.sim.liberoplus_assets import assets_fingerprint

        sha = assets_fingerprint(cfg.extra["liberoplus_assets"])
        if sha:
            out["liberoplus_assets_sha256"] = sha
    return out


def run(cfg: RunConfig, opts: ExecOptions) -> Summary:
    from bench.sim.render import setup_gl

    specs = plan(cfg)
    if not specs:  # a run dir of nothing, exit 0, would read as a finished run
        raise BenchError("these options select no episodes (the filters leave none: "
                         "--tasks, --dimensions, --difficulty, --classification, ...); widen "
                         "them (bench list --suite ... shows what a filter keeps)")
    keys = [s.episode_key for s in specs]
    if len(set(keys)) != len(keys):
        raise BenchError("internal: the plan has duplicate episode keys")
    from policies import policy_class

    pcls = policy_class(cfg.policy)
    rd = RunDir(opts.out, shard=f"shard{opts.shard[0]}of{opts.shard[1]}" if opts.shard else "")
    manifest = {"command": list(opts.command), "versions": versions(),
                "protocol": {"name": cfg.protocol, **_protocol_table(cfg, specs)},
                "seeds": list(cfg.seeds), "n_planned": len(specs),
                "policy": {"name": cfg.policy, "class": f"{pcls.__module__}.{pcls.__name__}",
                           "declared_protocol": pcls.protocol, "config": cfg.policy_config},
                "renderer": os.environ.get("MUJOCO_GL") or "auto"}
    from bench.core.provenance import fingerprint

    setup_gl()  # the renderer is part of the environment fingerprint
    manifest["renderer"] = os.environ.get("MUJOCO_GL")
    # The workers render, not this process: the first worker's GL implementation is recorded
    # (RunDir.check_fingerprint_key) and every later one must match it. Reading it here would
    # cost every `bench run` a robosuite import and a GL context (~1.5 s).
    manifest["fingerprint"] = {**fingerprint(), **input_fingerprint(cfg)}

    def same_plan(done: dict) -> None:
        stray = set(done) - set(keys)
        if stray:  # the same options plan other episodes now: never mix the two plans' rows
            raise BenchError(
                f"{len(stray)} of the {len(done)} episodes in {opts.out} are not in this plan, "
                "though the options are the same (an input file changed, such as the "
                "--classification JSON, or another version of the harness wrote them); pass a "
                "new --out" if stray != set(done) else
                f"none of the {len(done)} episodes in {opts.out} belong to this plan (written by "
                "another version of the harness?); pass a new --out")

    done = rd.open(cfg.as_dict(), manifest, check=same_plan)
    try:
        mine = specs[opts.shard[0]::opts.shard[1]] if opts.shard else specs
        todo = [s for s in mine if s.episode_key not in done
                or (opts.retry_errors and done[s.episode_key]["status"] != "ok")]
        summary = Summary(planned=len(mine), skipped=len(mine) - len(todo))
        if not todo:
            from bench.sim.video import sweep_partials

            sweep_partials(rd.path / "videos", mine)  # what a start killed outright left
            rd.announce()
            return summary
        backend = os.environ.get("MUJOCO_GL", "")
        t0 = time.time()
        try:
            if opts.executor == "ray":
                from bench.execution.ray_executor import run_ray

                run_ray(cfg, opts, todo, rd, summary, backend)
            else:
                LocalExecutor(cfg, opts, rd, summary, backend).run(todo)
        finally:
            # the workers are gone: what they left unfinished is no video (also of an earlier
            # start killed outright, or one with --video where this one has none)
            from bench.sim.video import sweep_partials

            sweep_partials(rd.path / "videos", mine)
        summary.wall_s = time.time() - t0
        return summary
    except BaseException as e:
        removed = rd.discard_if_unused()  # a start that failed before any episode leaves nothing
        if removed and rd.announced:  # else the error line alone: the dir is as it was, absent
            print(f"{opts.out}: removed (no episode was written)", file=sys.stderr)
        if isinstance(e, KeyboardInterrupt) and not rd.rows_written:
            # not "finished episodes are saved": this start saved none
            raise Interrupted("interrupted before any episode finished; nothing was saved"
                              if removed else "interrupted before this start finished an "
                              "episode (no episode row was written); run the same command to "
                              "resume") from None
        raise
    finally:
        rd.close()


def _protocol_table(cfg: RunConfig, specs: list[EpisodeSpec]) -> dict:
    by_suite = {}
    for s in specs:
        by_suite.setdefault(s.task_suite, {"max_steps": s.max_steps, "wait_steps": s.wait_steps,
                                           "replan_steps": s.replan_steps})
    return {"per_suite": by_suite}


#: how long a worker may take to load its policy before the run gives up on it
#: (BENCH_START_TIMEOUT_S overrides it)
_t = os.environ.get("BENCH_START_TIMEOUT_S", "600")
START_TIMEOUT_S = int(_t) if _t.isdigit() and int(_t) > 0 else 600


class LocalExecutor:
    spreads_gpus = True  # over this machine's GPUs (Ray places its actors itself)

    def __init__(self, cfg: RunConfig, opts: ExecOptions, rd: RunDir, summary: Summary,
                 backend: str):
        self.cfg, self.opts, self.rd, self.summary = cfg, opts, rd, summary
        self.ctx = mp.get_context("spawn")
        self.args = {"policy": cfg.policy, "policy_config": cfg.policy_config,
                     "parent_pid": os.getpid(),
                     "protocol": cfg.protocol, "hard_reset": opts.hard_reset,
                     "render_every_step": opts.render_every_step,
                     # absolute: a Ray actor does not share the driver's working directory
                     "video_dir": str((rd.path / "videos").resolve()) if opts.video else None,
                     "env": {k: os.environ[k] for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM",
                                                        "LIBERO_CONFIG_PATH") if k in os.environ}}
        if opts.workers > 1 and "LP_NUM_THREADS" not in os.environ:
            # Mesa's CPU renderer (llvmpipe) starts a thread per core in every process; with
            # several workers they only contend, so each renders on one thread.
            self.args["env"]["LP_NUM_THREADS"] = "1"
        self.gpus: list[str] = []
        if opts.workers > 1 and self.spreads_gpus:
            from bench.sim.render import local_gpu_split

            self.gpus, why = local_gpu_split(backend, str(cfg.policy_config.get("device", "")))
            if self.gpus:
                # as Ray gives each GPU actor its own: every worker loads its model and renders
                # on one GPU, instead of all of them on the first
                print(f"note: the workers are spread over GPUs {','.join(self.gpus)} "
                      "(each sees its GPU as cuda:0 and renders on it)", file=sys.stderr)
            elif why:
                print(f"note: the workers share the GPUs as they are ({why})",
                      file=sys.stderr)
        self.workers: dict[int, dict] = {}
        self.next_wid = 0
        self.attempts: collections.Counter = collections.Counter()
        #: episodes whose last attempt failed in a batch of several: retried alone, so that one
        #: episode that crashes its worker or its batched policy call does not take the same
        #: batch-mates down on every attempt
        self.solo: set[str] = set()
        self.batch_size: dict[str, int] = {}
        self.k = max(1, opts.envs_per_worker)
        if self.k > 1:
            from policies import policy_class

            if not policy_class(cfg.policy).batched:
                print(f"warning: policy {cfg.policy!r} does not accept a batch; "
                      "--envs-per-worker falls back to 1", file=sys.stderr)
                self.k = 1

    def spawn(self) -> None:
        from bench.execution.worker import worker_main

        wid = self.next_wid
        self.next_wid += 1
        inbox = self.ctx.Queue()
        # One pipe per worker for its messages, not one queue for all: a worker killed in the
        # middle of a write (the watchdog, the OOM killer) then poisons only its own pipe, which
        # reads as closed once this side's write end is closed, instead of a shared queue's lock
        # or a half-written message that would block every other worker and this reader.
        reader, writer = self.ctx.Pipe(duplex=False)
        args, gpu = self.args, None
        if self.gpus:  # a replacement takes the GPU its lost worker left
            from bench.sim.render import least_loaded

            gpu = least_loaded(self.gpus, [w.get("gpu") for w in self.workers.values()])
            args = dict(args, env={**args["env"], "CUDA_VISIBLE_DEVICES": gpu})
        p = self.ctx.Process(target=worker_main, args=(wid, args, inbox, writer),
                             daemon=True)
        p.start()
        writer.close()
        self.workers[wid] = {"proc": p, "inbox": inbox, "conn": reader, "specs": {},
                             "since": None, "ready": False, "scene": None,
                             "spawned": time.monotonic(), "gpu": gpu}

    def run(self, todo: list[EpisodeSpec]) -> None:
        groups: "collections.OrderedDict[str, collections.deque]" = collections.OrderedDict()
        for s in todo:
            groups.setdefault(s.scene, collections.deque()).append(s)
        self.groups = groups
        self.progress = Progress(len(todo), self.opts.quiet)
        n = max(1, min(self.opts.workers, len(todo)))
        self.n_initial, self.last_loss = n, ""  # workers with wid >= n replace lost ones
        for _ in range(n):
            self.spawn()
        remaining = len(todo)
        health_at = time.monotonic()
        try:
            while remaining:
                self.assign()
                conns = {w["conn"]: wid for wid, w in self.workers.items() if w["conn"]}
                ready = mp_connection.wait(list(conns), timeout=0.5)
                for conn in ready:
                    try:
                        msg = conn.recv()
                    except (EOFError, OSError):  # the worker is gone and its pipe drained
                        conn.close()
                        self.workers[conns[conn]]["conn"] = None
                        continue
                    remaining -= self.handle(msg)
                # also under steady traffic (many workers leave wait() idle rarely): a dead or
                # hung worker must not wait for a quiet moment
                if not ready or time.monotonic() - health_at > 1.0:
                    remaining -= self.check_health()
                    health_at = time.monotonic()
                if remaining and not self.workers:
                    raise BenchError(
                        f"every worker was lost and none could be replaced ({self.last_loss}); "
                        f"{remaining} episodes were not run; the rows so far are kept: fix the "
                        "cause and rerun the same command to resume")
        finally:
            for w in self.workers.values():
                try:
                    w["inbox"].put(None)
                except Exception:
                    pass
            for w in self.workers.values():
                w["proc"].join(timeout=10)
                if w["proc"].is_alive():
                    w["proc"].kill()
                if w["conn"] is not None:
                    w["conn"].close()

    def next_spec(self, w: dict):
        if w["scene"] in self.groups and self.groups[w["scene"]]:
            return self.groups[w["scene"]].popleft()
        busy = {x["scene"] for x in self.workers.values() if x is not w}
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

    def assign(self) -> None:
        for w in self.workers.values():
            if w["ready"] and not w["specs"]:
                batch = self.take_batch(w)
                if not batch:
                    return
                w["specs"] = {s.episode_key: s for s in batch}
                w["since"], w["n"] = time.time(), len(batch)
                w["started"] = w["since"]  # the batch's start, for a lost episode's wall_s
                w["inbox"].put([(s.to_dict(), self.attempts[s.episode_key]) for s in batch])

    def handle(self, msg) -> int:
        kind, wid, payload = msg
        w = self.workers.get(wid)
        if w is None:
            return 0
        if kind == "ready":
            try:
                # the same renderer and policy as the rows here
                self.rd.check_fingerprint_key("gl", payload.get("gl"), f"worker {wid}")
                self.rd.check_policy(payload["policy"])
            except BenchError as e:
                if wid < self.n_initial:
                    raise
                self.give_up(wid, str(e))
                return 0
            w["ready"] = True
            self.rd.announce()
        elif kind == "fatal":
            if wid < self.n_initial:  # a start that fails: the config, the policy, the machine
                raise BenchError(payload)
            self.give_up(wid, payload)
        elif kind == "stop":  # what every later episode would hit: the run stops here
            raise BenchError(payload)
        elif kind == "start":
            w["since"] = time.time()
        elif kind == "row":
            spec = w["specs"].pop(payload["episode_key"])
            # the watchdog restarts for the batch's episodes still running
            w["since"], w["n"] = time.time(), len(w["specs"])
            return self.record(spec, payload)
        return 0

    def record(self, spec: EpisodeSpec, row: dict) -> int:
        """Write a finished attempt; return 1 when the key is settled, 0 when it is retried."""
        if row["status"] != "ok" and self.attempts[spec.episode_key] <= self.opts.retries:
            if self.batch_size.get(spec.episode_key, 1) > 1:
                self.solo.add(spec.episode_key)
            self.rd.append_attempt(row)
            self.groups.setdefault(spec.scene, collections.deque()).appendleft(spec)
            self.groups.move_to_end(spec.scene, last=False)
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
        row.update(status="error", error=reason, attempt=self.attempts[spec.episode_key],
                   protocol=self.cfg.protocol, worker=wid, success="", steps="",
                   wall_s=round(time.time() - since, 3), finished_at=finished_at())
        return self.record(spec, row)

    def give_up(self, wid: int, why: str) -> None:
        """A worker started in place of a lost one could not start (its policy no longer loads:
        a GPU still full, a mount gone): the sweep goes on with the workers it has. It holds no
        spec (specs go only to ready workers). The run loop stops once none is left."""
        w = self.workers.pop(wid, None)
        if w is None:
            return
        w["proc"].kill()
        w["proc"].join(timeout=10)
        if w["conn"] is not None:
            w["conn"].close()
            w["conn"] = None
        self.last_loss = f"replacement worker {wid}: {why}"
        print(f"warning: gave up replacing a worker: {why}; going on with {len(self.workers)} "
              "workers", file=sys.stderr)

    def drain(self, w: dict) -> int:
        """Read what a dead or killed worker left in its pipe, then close it. A message cut
        off half-way (killed mid-write) reads as EOF: only that worker's pipe is lost."""
        settled, conn = 0, w["conn"]
        if conn is None:
            return 0
        try:
            while conn.poll():
                settled += self.handle(conn.recv())
        except (EOFError, OSError):
            pass
        finally:
            conn.close()
            w["conn"] = None
        return settled

    def check_health(self) -> int:
        settled = 0
        for wid, w in list(self.workers.items()):
            alive = w["proc"].is_alive()
            hung = (w["specs"] and w["since"] is not None
                    and time.time() - w["since"] > self.deadline(w.get("n", 1)))
            stuck = not w["ready"] and time.monotonic() - w["spawned"] > START_TIMEOUT_S
            if alive and not hung and not stuck:
                continue
            if hung or stuck:
                w["proc"].kill()
                w["proc"].join(timeout=10)
            if stuck and alive:  # loading its policy (a dead mount, a wedged GPU) for ever
                del self.workers[wid]
                if w["conn"] is not None:
                    w["conn"].close()
                    w["conn"] = None
                if wid < self.n_initial:
                    raise BenchError(f"worker {wid} did not start within {START_TIMEOUT_S} s "
                                     "(still loading its policy); check what the policy loads, "
                                     "or raise BENCH_START_TIMEOUT_S for a slow load")
                self.last_loss = f"replacement worker {wid}: did not start within " \
                                 f"{START_TIMEOUT_S} s"
                print(f"warning: gave up replacing a worker: it did not start within "
                      f"{START_TIMEOUT_S} s; going on with {len(self.workers)} workers",
                      file=sys.stderr)
                continue
            if hung:
                reason = self.timeout_reason(w.get("n", 1))
            else:
                reason = f"worker: process died (exit code {w['proc'].exitcode})"
            settled += self.drain(w)  # what it wrote before it went counts (a row, a fatal)
            if wid not in self.workers:  # its "fatal" made handle() give it up
                continue
            del self.workers[wid]
            self.last_loss = f"worker {wid}: {reason}"
            for spec in w["specs"].values():
                settled += self.infra_error(spec, reason, wid, w.get("started") or w["since"])
            if not w["ready"] and not w["specs"]:
                if wid < self.n_initial:
                    raise BenchError(f"a worker died while starting ({reason}); run with "
                                     "--workers 1 to see its error")
                print(f"warning: gave up replacing a worker: it died while starting ({reason}); "
                      f"going on with {len(self.workers)} workers", file=sys.stderr)
                continue
            if any(self.groups.values()) or any(x["specs"] for x in self.workers.values()):
                self.spawn()
        return settled
