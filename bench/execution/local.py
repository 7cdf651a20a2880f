"""The local executor: the specs on spawned worker processes of this machine.

Non-obvious behaviours:
- Workers are spawned (not forked) and pull one batch at a time; the parent knows which
  episodes each worker holds, so a worker that dies or hangs past ``episode_timeout`` is
  killed, its episodes get an error row (or a retry) and a fresh worker takes its place.
- Each worker has its own pipe to the parent (see ``spawn``), so one killed mid-write loses only
  its own messages.
- With several workers and several GPUs under a renderer that does not read
  CUDA_VISIBLE_DEVICES, each worker gets one GPU (as Ray gives each GPU actor its own).
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection as mp_connection
import os
import sys
import time
from typing import TYPE_CHECKING

from bench.core.errors import BenchError
from bench.execution.base import Executor

if TYPE_CHECKING:
    from bench.core.spec import EpisodeSpec

#: how long a worker may take to load its policy before the run gives up on it
#: (BENCH_START_TIMEOUT_S overrides it)
_t = os.environ.get("BENCH_START_TIMEOUT_S", "600")
START_TIMEOUT_S = int(_t) if _t.isdigit() and int(_t) > 0 else 600


class LocalExecutor(Executor):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.ctx = mp.get_context("spawn")
        self.workers: dict[int, dict] = {}
        self.n_initial = 0  # workers with wid >= n_initial replace lost ones

    def spread_gpus(self) -> list[str]:
        if self.opts.workers <= 1:
            return []
        from bench.sim.render import local_gpu_split

        gpus, why = local_gpu_split(self.backend, str(self.cfg.policy_config.get("device", "")))
        if gpus:
            # as Ray gives each GPU actor its own: every worker loads its model and renders on
            # one GPU, instead of all of them on the first
            print(f"note: the workers are spread over GPUs {','.join(gpus)} "
                  "(each sees its GPU as cuda:0 and renders on it)", file=sys.stderr)
        elif why:
            print(f"note: the workers share the GPUs as they are ({why})", file=sys.stderr)
        return gpus

    def busy_scenes(self, w: dict) -> set:
        return {x["scene"] for x in self.workers.values() if x is not w}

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
        self.queue(todo)
        n = max(1, min(self.opts.workers, len(todo)))
        self.n_initial = n
        for _ in range(n):
            self.spawn()
        try:
            self.loop(len(todo))
        finally:
            self.stop_workers()

    def loop(self, remaining: int) -> None:
        """Hand out batches and take rows until every spec is settled."""
        health_at = time.monotonic()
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

    def stop_workers(self) -> None:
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
        """Kill hung workers, give up ones stuck loading, and settle the episodes of the dead;
        a lost worker is replaced while specs are left."""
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
                self.never_started(wid, w)
                continue
            settled += self.lost(wid, w, hung)
        return settled

    def never_started(self, wid: int, w: dict) -> None:
        del self.workers[wid]
        if w["conn"] is not None:
            w["conn"].close()
            w["conn"] = None
        if wid < self.n_initial:
            raise BenchError(f"worker {wid} did not start within {START_TIMEOUT_S} s "
                             "(still loading its policy); check what the policy loads, "
                             "or raise BENCH_START_TIMEOUT_S for a slow load")
        self.last_loss = f"replacement worker {wid}: did not start within {START_TIMEOUT_S} s"
        print(f"warning: gave up replacing a worker: it did not start within "
              f"{START_TIMEOUT_S} s; going on with {len(self.workers)} workers", file=sys.stderr)

    def lost(self, wid: int, w: dict, hung: bool) -> int:
        """A worker that died or was killed as hung: what it wrote before it went counts (a row,
        a fatal); its other episodes get error rows (or retries)."""
        if hung:
            reason = self.timeout_reason(w.get("n", 1))
        else:
            reason = f"worker: process died (exit code {w['proc'].exitcode})"
        settled = self.drain(w)
        if wid not in self.workers:  # its "fatal" made handle() give it up
            return settled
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
            return settled
        if any(self.groups.values()) or any(x["specs"] for x in self.workers.values()):
            self.spawn()
        return settled
