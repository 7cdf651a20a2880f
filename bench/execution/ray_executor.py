"""The same episode plan on a Ray cluster; rows stream back into the same run dir.

Env workers are Ray actors (each with its own GL context, scenes and, by default, its own policy;
``bench.execution.ray_actors``). With ``ray_policy_actors=N`` the policy lives in N policy actors
instead (one GPU each where the cluster has GPUs) and env actors call them: the layout for
in-process WAMs. Every actor reports its environment fingerprint (package versions, renderer); a
mismatch with the driver, which wrote the manifest, is refused before any episode runs, so rows
never mix environments. The GL implementation ("gl") is the actors' own, not the driver's (a head
node without a GPU may drive GPU workers): the first actor records it in the manifest and every
other one must match it. With --video an env actor records into a folder of its own node and
sends each finished video with its row: the driver, the run dir's only writer, saves it (no
shared filesystem needed). Importing this module does not import Ray.
"""

from __future__ import annotations

import sys
import time

from bench.core.errors import BenchError
from bench.core.provenance import check_fingerprint, fingerprint
from bench.execution.base import Executor
from bench.execution.ray_actors import remote_classes
from bench.execution.ray_cluster import START_TIMEOUT_S, connect, startup_error


class RayExecutor(Executor):
    """The shared scheduling, retries and single writer of ``Executor``; Ray actors in place of
    processes."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.actors, self.inflight = {}, {}  # wid -> actor; a batch's stream -> its state
        self.pending = {}  # wid -> (actor, refs, started): replacements still starting
        self._state = {}  # wid -> {"scene", "since"}: what the scheduler knows of each actor
        self.policy_actors = []
        self.pol_of = {}  # env actor wid -> the slot of the policy actor it calls
        self.pol_gen, self.gen_of = [], {}  # restarts per policy slot; the one each wid calls
        self.n_initial = 0  # later wids replace lost ones
        self.ran = set()  # the env actors that have begun a batch

    def busy_scenes(self, w: dict) -> set:
        return {st["scene"] for st in self._state.values() if st is not w}

    def run(self, todo) -> None:
        self.ray = ray = connect(self.opts)
        self.EnvActor, self.PolicyActor = remote_classes(ray)
        mine = fingerprint()  # the driver renders nothing: "gl" comes from the actors
        self.start_policy_actors(int(self.opts.ray_policy_actors or 0), mine)
        self.queue(todo)
        self.n_initial = max(1, min(self.opts.workers, len(todo)))
        try:
            for i in range(self.n_initial):
                self.admit(*self.start_actor(i), mine)
            self.loop(len(todo), mine)
        finally:
            self.stop_actors()

    def loop(self, remaining: int, mine: dict) -> None:
        """Hand out batches and take rows until every spec is settled."""
        while remaining:
            for wid in list(self.actors):
                if wid not in {v["wid"] for v in self.inflight.values()}:
                    self.dispatch(wid)
            if not self.inflight and not self.pending:
                break
            if self.inflight:  # until a row (or a loss) comes back, or a second
                self.ray.wait(list(self.inflight), num_returns=1, timeout=1.0)
            else:  # every worker lost, replacements starting
                time.sleep(0.5)
            remaining -= self.drain(mine)
            remaining -= self.watchdog(mine)
            self.check_pending(mine)
            if remaining and not self.actors and not self.pending:
                raise BenchError(
                    f"every Ray env worker was lost and none could be replaced "
                    f"({self.last_loss}); {remaining} episodes were not run; the rows so far "
                    "are kept: fix the cluster and rerun the same command to resume")

    def stop_actors(self) -> None:
        ray = self.ray
        if not self.inflight and self.actors:  # idle: each removes its node folder first
            try:
                ray.get([a.remove_folder.remote() for a in self.actors.values()], timeout=10)
            except Exception:  # noqa: BLE001 - left for the next actor there to sweep
                pass
        for a in [*self.actors.values(), *(p[0] for p in self.pending.values())]:
            ray.kill(a)
        for a in self.policy_actors:
            ray.kill(a)

    def new_policy_actor(self):
        """One shared policy actor: 1 CPU, and 1 GPU where the cluster has GPUs."""
        gpus = self.ray.cluster_resources().get("GPU", 0)
        return self.PolicyActor.options(num_cpus=1, num_gpus=1 if gpus >= 1 else 0).remote(
            self.cfg.policy, self.cfg.policy_config)

    def start_policy_actors(self, n: int, mine: dict) -> None:
        """Start the shared policy actors and wait until every one has loaded its policy and
        shown the driver's environment, before any env actor takes a CPU that a policy actor
        would need: a policy that cannot load, or cannot be placed, stops the run with one line
        instead of leaving env actors waiting on it."""
        ray = self.ray
        res = ray.cluster_resources()
        gpus, cpus = res.get("GPU", 0), res.get("CPU", 0)
        need = "1 CPU and 1 GPU" if gpus >= 1 else "1 CPU"
        for _ in range(n):
            self.policy_actors.append(self.new_policy_actor())
            self.pol_gen.append(0)
        try:
            for i, actor in enumerate(self.policy_actors):
                try:
                    # the model runs here: its torch, numpy, ... must be the driver's too
                    check_fingerprint(mine, ray.get(actor.fingerprint.remote(),
                                                    timeout=START_TIMEOUT_S), skip=("gl",))
                    ray.get(actor.identity.remote(), timeout=START_TIMEOUT_S)
                except ray.exceptions.GetTimeoutError:
                    raise BenchError(
                        f"Ray policy actor {i} did not start within {START_TIMEOUT_S} s (each "
                        f"needs {need}; the cluster has {cpus:g} CPUs and {gpus:g} GPUs); lower "
                        "--ray-policy-actors or add nodes") from None
                except ray.exceptions.RayError as e:
                    raise BenchError(startup_error(str(e))) from None
        except BaseException:
            for actor in self.policy_actors:
                ray.kill(actor)
            raise

    def start_actor(self, slot: int):
        """Start env actor ``wid``; ``slot`` picks its policy actor (slot mod N). A replacement
        takes its lost actor's slot, so env actors never pile onto one policy actor."""
        wid = self.next_wid
        self.next_wid += 1
        self.pol_of[wid] = slot
        refs = {}
        pol = None
        if self.policy_actors:
            k = slot % len(self.policy_actors)
            pol, self.gen_of[wid] = self.policy_actors[k], self.pol_gen[k]
            refs["policy_fingerprint"] = pol.fingerprint.remote()  # a restarted one too
        actor = self.EnvActor.options(num_cpus=1).remote(self.args, wid, pol)
        refs.update(fingerprint=actor.fingerprint.remote(),
                    identity=actor.policy_identity.remote())
        return wid, actor, refs, time.time()

    def admit(self, wid, actor, refs: dict, started: float, mine: dict) -> None:
        """Wait for a started env actor, check its environment and policy, and take it on; on
        any failure kill it and raise a one-line BenchError."""
        left = max(0.0, START_TIMEOUT_S - (time.time() - started))
        try:
            if "policy_fingerprint" in refs:
                check_fingerprint(mine, self.ray.get(refs["policy_fingerprint"], timeout=left),
                                  skip=("gl",))
            theirs = self.ray.get(refs["fingerprint"], timeout=left)
            check_fingerprint(mine, theirs, skip=("gl",))
            self.rd.check_fingerprint_key("gl", theirs.get("gl"), f"Ray env worker {wid}")
            self.rd.check_policy(self.ray.get(refs["identity"], timeout=left))
        except BenchError:
            self.ray.kill(actor)
            raise
        except self.ray.exceptions.GetTimeoutError:
            # not placed (no free CPU: --workers above the cluster's) or stuck loading
            self.ray.kill(actor)
            cpus = self.ray.cluster_resources().get("CPU", 0)
            held = f"{len(self.actors)} workers" + (
                f" and {len(self.policy_actors)} policy actors" if self.policy_actors else "")
            raise BenchError(f"Ray env worker {wid} did not start within {START_TIMEOUT_S} s "
                             f"(the cluster has {cpus:g} CPUs, {held} already hold one each); "
                             "lower --workers or add nodes") from None
        except self.ray.exceptions.RayError as e:
            # its __init__ (or describing its policy) raised, its node died, its runtime env
            # failed: say why, in a line
            self.ray.kill(actor)
            raise BenchError(startup_error(str(e))) from None
        self.actors[wid] = actor
        self._state[wid] = {"scene": None, "since": None}
        self.rd.announce()

    def check_pending(self, mine: dict) -> None:
        """Take on the replacement actors that have started; a replacement that cannot start
        (its node is gone, the cluster has no CPU left, it fails its checks) is given up with a
        warning and the sweep goes on with the workers it has. The loop never blocks on one."""
        for wid, (actor, refs, started) in list(self.pending.items()):
            done, _ = self.ray.wait(list(refs.values()), num_returns=len(refs), timeout=0)
            if len(done) < len(refs) and time.time() - started < START_TIMEOUT_S:
                continue
            del self.pending[wid]
            try:
                self.admit(wid, actor, refs, started, mine)
            except BenchError as e:
                self.last_loss = f"replacement worker {wid}: {e}"
                print(f"warning: gave up replacing a Ray worker: {e}; going on with "
                      f"{len(self.actors)} workers", file=sys.stderr)

    def dispatch(self, wid: int) -> None:
        if self.policy_actors:  # it was busy when its policy actor was restarted: the handle
            k = self.pol_of[wid] % len(self.policy_actors)  # it holds is dead, replace it first
            if self.gen_of.get(wid) != self.pol_gen[k]:
                self.lost(wid, [], time.time(), "worker: its Ray policy actor was restarted",
                          None)
                return
        batch = self.take_batch(self._state[wid])
        if batch:
            try:
                # backpressure 1: the actor goes on only once the driver holds its last row, so
                # an actor that dies right after an episode ends cannot take that row with it
                gen = self.actors[wid].run_batch.options(
                    num_returns="streaming", _generator_backpressure_num_objects=1).remote(
                    [(s.to_dict(), self.attempts[s.episode_key]) for s in batch])
            except Exception as e:  # a handle Ray already knows is dead
                self.requeue(wid, batch, f"worker: Ray actor died ({type(e).__name__})")
                return
            now = time.time()
            # left: the episodes still running; the watchdog restarts as each row comes in;
            # begun: the actor has said it began the batch (before that, nothing of it ran)
            self.inflight[gen] = {"wid": wid, "left": {s.episode_key: s for s in batch},
                                  "started": now, "since": now, "begun": False}

    def collect(self, gen, mine) -> int:
        """Take the next row a batch has streamed back (or how it ended)."""
        st = self.inflight[gen]
        wid, left = st["wid"], st["left"]
        try:
            item = self.ray.get(next(gen))
        except StopIteration:  # the generator ended with episodes unanswered: never expected
            del self.inflight[gen]
            return self.lost(wid, list(left.values()), st["started"],
                             "worker: Ray actor returned early", mine)
        except Exception as e:  # the actor died (segfault, OOM, node loss)
            del self.inflight[gen]
            reason = f"worker: Ray actor died ({type(e).__name__})"
            if not st["begun"]:  # dead before it began this batch (died idle): nothing ran
                return self.requeue(wid, list(left.values()), reason)
            return self.lost(wid, list(left.values()), st["started"], reason, mine)
        if "batch_started" in item:  # as the local worker's "start": its watchdog starts now
            st["begun"], st["since"] = True, time.time()
            self.ran.add(wid)
            return 0
        if "run_stopped" in item:
            del self.inflight[gen]
            self.ray.kill(self.actors.pop(wid))
            raise BenchError(item["run_stopped"])
        if "policy_actor_lost" in item:
            del self.inflight[gen]
            settled = self.restart_policy_actor(wid, item["policy_actor_lost"], mine)
            return settled + self.lost(wid, list(left.values()), st["started"], "worker: Ray "
                                       f"policy actor died ({item['policy_actor_lost']})", mine)
        spec = left.pop(item["episode_key"])
        st["since"] = time.time()
        if not left:  # the batch is in: the actor takes the next one
            del self.inflight[gen]
        video = item.pop("_video", None)
        if video is not None:  # saved before its row: a row never stands for a missing file
            from bench.sim.video import publish
            from bench.execution.worker import Worker

            lost = publish(self.args["video_dir"], spec, bool(int(item["success"])), video)
            if lost:
                Worker.video_lost(item, lost)
        self.publish_sides(spec, item)
        return self.record(spec, item)

    def publish_sides(self, spec, item: dict) -> None:
        """The trace and recording an actor sent with its row, saved in the run dir before the
        row (by way of .partial, fsynced, renamed); one that cannot be saved flags the row."""
        from bench.sim.recording import recording_name
        from bench.sim.traces import publish, side_lost, trace_name

        for field, arg, name_of, flag in (("_trace", "traces_dir", trace_name, "trace_lost"),
                                          ("_recording", "record_dir", recording_name,
                                           "recording_lost")):
            data = item.pop(field, None)
            if data is not None:
                lost = publish(self.args[arg], name_of(spec.episode_key), data)
                if lost:
                    side_lost(item, {flag: lost})

    def restart_policy_actor(self, wid: int, why: str, mine: dict) -> int:
        """The policy actor env actor ``wid`` calls is gone: start a new one in its slot, once
        (the other env actors of the slot report the same death). Env actors hold the old
        handle, so they are replaced: the idle ones at once (no episode lost), the busy ones as
        they report the death; the replacements call the new actor, and one that cannot load
        leaves them given up. Returns the episodes settled (none: idle actors hold none)."""
        k = self.pol_of[wid] % len(self.policy_actors)
        if self.gen_of.get(wid) != self.pol_gen[k]:
            return 0  # already restarted for an earlier report
        self.ray.kill(self.policy_actors[k])
        self.policy_actors[k] = self.new_policy_actor()
        self.pol_gen[k] += 1
        print(f"warning: Ray policy actor {k} died ({why}); starting a new one", file=sys.stderr)
        busy = {v["wid"] for v in self.inflight.values()}
        settled = 0
        for other in [w for w in self.actors if w != wid and w not in busy
                      and self.pol_of[w] % len(self.policy_actors) == k]:
            settled += self.lost(other, [], time.time(), "worker: its Ray policy actor died",
                                 mine)
        return settled

    def drain(self, mine) -> int:
        """Take every row (or loss) already back from any actor, not one per pass: a row that
        came back in time is never left waiting while the watchdog times its batch out."""
        settled = 0
        while self.inflight:
            ready, _ = self.ray.wait(list(self.inflight), num_returns=len(self.inflight),
                                     timeout=0, fetch_local=False)
            if not ready:
                return settled
            for gen in ready:
                if gen in self.inflight:
                    settled += self.collect(gen, mine)
        return settled

    def watchdog(self, mine) -> int:
        def late():
            return [(gen, st) for gen, st in self.inflight.items()
                    if time.time() - st["since"] > self.deadline(len(st["left"]))]

        if not late():
            return 0
        # what came back before the deadline counts (the local executor drains a hung
        # worker's pipe too): only a batch whose row has not arrived is timed out
        settled = self.drain(mine)
        for gen, st in late():
            del self.inflight[gen]
            n = len(st["left"])
            if not st["begun"]:  # never began the batch (unreachable since it was handed it)
                settled += self.requeue(st["wid"], list(st["left"].values()),
                                        f"worker: Ray actor did not begin its batch within "
                                        f"{self.deadline(n):g} s")
                continue
            settled += self.lost(st["wid"], list(st["left"].values()), st["started"],
                                 self.timeout_reason(n), mine)
        return settled

    def requeue(self, wid, batch, reason) -> int:
        """Env actor ``wid`` was dead (or unreachable) before it began ``batch``: as a dead idle
        worker on the local executor, it costs no row and no attempt; the batch goes back to
        the front of the queue and the actor is replaced. A replacement that dies so before it
        ever began a batch is given up, as one that cannot start: an actor that dies at every
        start cannot loop, the run stops with one line once no worker is left. Returns 0."""
        for s in reversed(batch):  # one scene; back in its order, ahead of the rest
            self.attempts[s.episode_key] -= 1
            self.put_back(s)
        if wid in self.ran or wid < self.n_initial:
            return self.lost(wid, [], time.time(), reason, None)
        self.ray.kill(self.actors.pop(wid))
        self._state.pop(wid, None)
        self.last_loss = f"replacement worker {wid}: {reason} before it began an episode"
        print(f"warning: gave up replacing a Ray worker: worker {wid} ({reason}) before it "
              f"began an episode; going on with {len(self.actors)} workers", file=sys.stderr)
        return 0

    def lost(self, wid, batch, t0, reason, mine) -> int:
        self.ray.kill(self.actors.pop(wid))
        self._state.pop(wid, None)
        self.last_loss = f"worker {wid}: {reason}"
        settled = sum(self.infra_error(spec, reason, wid, t0) for spec in batch)
        if any(self.groups.values()):
            new = self.start_actor(self.pol_of[wid])
            self.pending[new[0]] = new[1:]
            print(f"warning: replacing Ray worker {wid} with {new[0]}: {reason}",
                  file=sys.stderr)
        return settled
