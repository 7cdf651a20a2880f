"""A worker: owns its GL context, its built scenes and one policy instance.

Runs in a spawned process (never forked once GL or torch is loaded). It receives specs one at a
time and answers each with exactly one row, ok or error; an exception never escapes an episode.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime
import os
import signal
import sys
import time
import zlib

import numpy as np

from bench.core.errors import BenchError, EpisodeError, RunStopped
from bench.core.provenance import policy_identity
from bench.core.spec import EpisodeSpec, canonical_json

MAX_SCENES = 1  # built scenes kept per worker (LRU); one LIBERO scene holds ~1.7 GB here


def spec_rng(spec: EpisodeSpec, name: str) -> np.random.Generator:
    """The generator of one perturbation in one episode: a function of the scene, never the policy."""
    return np.random.default_rng(np.random.SeedSequence(
        [int(spec.draw_key, 16) % 2**63, zlib.crc32(name.encode())]))


def rss_mb() -> float:
    """This process's resident memory now (MB), recorded per row to watch long sweeps."""
    try:
        with open("/proc/self/statm") as f:
            return round(int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20, 1)
    except (OSError, ValueError):
        return 0.0


def finished_at() -> str:
    """A row's finish time (UTC, ISO 8601): the later of two rows of one status wins."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def base_row(spec: EpisodeSpec) -> dict:
    return {
        "episode_key": spec.episode_key, "scene_key": spec.scene_key, "policy": spec.policy,
        "suite": spec.suite, "task_suite": spec.task_suite, "task_id": spec.task_id,
        "task_name": spec.task_name, "instruction": spec.instruction, "dimension": spec.dimension,
        "variant": canonical_json(spec.variant), "level": spec.level, "fidelity": spec.fidelity,
        "difficulty": spec.difficulty, "flags": spec.flags, "init_state": spec.init_state,
        "seed": spec.seed, "max_steps": spec.max_steps,
    }


@dataclasses.dataclass
class EpisodeState:
    """One episode of a worker's batch, from its start to its row: what the lockstep loop needs
    to step it (its generator and the observation it waits on a chunk for) and what its row is
    built from (the row so far, its start time, the policy time it waited)."""

    spec: EpisodeSpec
    row: dict
    slot: int = 0  # its env's place in the batch (K envs of one scene live at once)
    t0: float = dataclasses.field(default_factory=time.perf_counter)
    gen: object = None  # episode_steps(...), a generator answered with action chunks
    obs: object = None  # set while the episode needs a chunk; None once it has ended
    recorder: object = None  # its video Recorder, with --video
    log: object = None  # its EpisodeLog (bench.sim.traces): its trace and rerun recording
    scene: str | None = None  # the scene file built for it (a perturbation may write its own)
    policy_s: float = 0.0
    done: bool = False  # its row is complete


class Worker:
    def __init__(self, policy_name: str, policy_config: dict, protocol: str, video_dir=None,
                 hard_reset: bool = False, render_every_step: bool = False, wid: int = 0,
                 policy=None, traces_dir=None, record_dir=None):
        from policies import make_policy

        self.policy = policy if policy is not None else make_policy(policy_name, policy_config)
        self.protocol = protocol
        from bench.core.vocab import get_protocol

        self.strict_chunks = get_protocol(protocol).strict_chunks
        served = (getattr(self.policy, "server_metadata", None) or {}).get("protocol")
        if wid == 0 and isinstance(served, str) and served != protocol:
            print(f"warning: the server's policy declares the {served!r} protocol but this run "
                  f"uses {protocol!r} (step limits, wait steps, replan); pass --protocol {served} "
                  "to evaluate it as it was trained", file=sys.stderr)
        self.video_dir = video_dir
        self.traces_dir, self.record_dir = traces_dir, record_dir  # None: not written
        self.hard_reset = hard_reset
        self.render_every_step = render_every_step
        self.wid = wid
        self.envs: collections.OrderedDict = collections.OrderedDict()
        self.slots = 1
        self._init_cache: dict = {}

    def env_for(self, spec: EpisodeSpec, slot: int = 0, scene: str | None = None):
        """The built scene ``scene`` (default the spec's), reused while it stays in the LRU."""
        from bench.sim.env import LiberoEnv

        scene = scene or spec.scene
        key = (scene, spec.image_size, slot)
        if key in self.envs:
            self.envs.move_to_end(key)
            return self.envs[key]
        while len(self.envs) >= max(MAX_SCENES, self.slots):
            _, old = self.envs.popitem(last=False)
            old.close()
        try:
            env = LiberoEnv(scene, image_size=spec.image_size, hard_reset=self.hard_reset,
                            render_every_step=self.render_every_step)
        except Exception as e:
            raise EpisodeError("env_build", f"{type(e).__name__}: {e}") from e
        self.envs[key] = env
        return env

    def drop_env(self, spec: EpisodeSpec, slot: int = 0, scene: str | None = None) -> None:
        env = self.envs.pop((scene or spec.scene, spec.image_size, slot), None)
        if env is not None:
            env.close()

    def init_state(self, spec: EpisodeSpec):
        from bench.sim.libero import load_init_states

        if spec.init_states_file not in self._init_cache:
            try:
                states = load_init_states(spec.init_states_file)
            except Exception as e:  # missing, truncated or foreign file: this episode's error
                raise EpisodeError("reset", f"cannot load init states {spec.init_states_file}: "
                                   f"{type(e).__name__}: {e}") from None
            self._init_cache = {spec.init_states_file: states}
        states = self._init_cache[spec.init_states_file]
        return states[spec.init_state] if states.ndim == 2 else states

    def perturbations(self, spec: EpisodeSpec) -> list:
        from perturbations import PERTURBATIONS

        out = []
        for name, params in spec.perturbations:
            try:
                p = PERTURBATIONS.get(name)(**params)
                out.append((p, p.sample(spec_rng(spec, name))))
            except Exception as e:
                raise EpisodeError("perturb", f"{type(e).__name__}: {e}") from e
        return out

    @staticmethod
    def scene_for(spec: EpisodeSpec, perts: list) -> str:
        """The scene file to build: the spec's, or the one a scene-rebuilding perturbation
        (adding objects) writes for its realised parameters."""
        scene = spec.scene
        for p, realised in perts:
            if p.rebuilds_scene:
                try:
                    scene = p.scene(scene, realised) or scene
                except Exception as e:
                    raise EpisodeError("perturb", f"{type(e).__name__}: {e}") from e
        return scene

    def start(self, spec: EpisodeSpec, attempt: int, slot: int = 0) -> EpisodeState:
        """Build what the episode needs; returns its state (row, generator, first obs)."""
        from bench.execution.episode import episode_steps

        row = base_row(spec)
        row.update(attempt=attempt, protocol=self.protocol, worker=self.wid)
        st = EpisodeState(spec, row, slot)
        try:
            perts = self.perturbations(spec)
            st.scene = self.scene_for(spec, perts)
            env = self.env_for(spec, slot, st.scene)
            if perts:
                row["variant"] = canonical_json({p.name: r for p, r in perts})
                levels = [p.level(r) for p, r in perts if p.level(r) is not None]
                if spec.suite != "libero_plus":  # official variants keep their difficulty level
                    row["level"] = max(levels) if levels else spec.level
            if self.video_dir:
                from bench.sim.video import Recorder

                st.recorder = Recorder(self.video_dir, spec)  # never raises: a side output
            if self.traces_dir or self.record_dir:
                from bench.sim.traces import EpisodeLog

                st.log = EpisodeLog(spec, self.traces_dir, self.record_dir,  # never raises
                                    attempt)
            st.gen = episode_steps(env, self.policy, spec, self.init_state(spec), perts,
                                   st.recorder, strict_chunks=self.strict_chunks, log=st.log)
            self.advance(st, None)
            if perts:  # after_reset may record what it realised in the scene (placed objects)
                row["variant"] = canonical_json({p.name: r for p, r in perts})
        except (EpisodeError, BenchError) as e:
            self.fail(st, e)
        return st

    def advance(self, st: EpisodeState, chunk) -> None:
        """Send a chunk (None to start); leaves ``st.obs`` set while the episode needs actions."""
        try:
            st.obs = next(st.gen) if chunk is None else st.gen.send(chunk)
        except StopIteration as stop:
            st.obs = None
            out = dict(stop.value)
            ended = out.pop("ended", None)
            short = out.pop("short_chunk", None)
            # policy_s: the worker's timing of the calls that answered this episode
            st.row.update(out, status="ok", error="", policy_s=round(st.policy_s, 3))
            if ended:  # a failure the policy caused: counted, and said why
                kind, why = ended
                st.row["error"] = f"{kind}: {why}"[:500]
                self.flag(st.row, kind)
                if kind == "sim_unstable":  # its simulator state is garbage: build it anew
                    self.drop_env(st.spec, st.slot, st.scene)
            if short is not None:  # its chunks were shorter than the protocol's replan
                self.flag(st.row, "short_chunk")
            if st.recorder:
                lost = st.recorder.close(bool(out["success"]))
                if lost:  # the episode ran: its row stands, flagged; the video is lost
                    self.video_lost(st.row, lost)
            if st.log:  # written before its row: a row never stands for a missing file
                from bench.sim.traces import side_lost

                side_lost(st.row, st.log.close(out, st.row["variant"]))
            self.finish(st)
        except (EpisodeError, BenchError) as e:
            self.fail(st, e)

    @staticmethod
    def flag(row: dict, flag: str) -> None:
        row["flags"] = ";".join(filter(None, [row.get("flags"), flag]))

    @classmethod
    def video_lost(cls, row: dict, why) -> None:
        """The episode ran and its row stands, flagged: only its video is lost."""
        cls.flag(row, "video_lost")
        print(f"warning: video of {row['episode_key']} not saved: {why}", file=sys.stderr)

    def fail(self, st: EpisodeState, e: Exception) -> None:
        phase = getattr(e, "phase", "config")
        if phase in ("env_build", "reset", "step", "render", "sim_unstable"):
            self.drop_env(st.spec, st.slot, st.scene)
        st.obs = None
        st.row.update(status="error", error=str(e)[:500], success="", steps="",
                      wall_s=round(time.perf_counter() - st.t0, 3), end_reason="error",
                      goal_final="", goal_best="", goal_held="")
        if st.recorder:
            st.recorder.abort()
        if st.log:
            st.log.abort()
        self.finish(st)

    @staticmethod
    def finish(st: EpisodeState) -> None:
        st.row["finished_at"] = finished_at()
        st.row["rss_mb"] = rss_mb()
        st.done = True

    def run(self, spec: EpisodeSpec, attempt: int = 1) -> dict:
        return self.run_batch([(spec, attempt)])[0]

    def run_batch(self, items: list) -> list[dict]:
        """K episodes in lockstep (``iter_batch``); the rows in the order of ``items``."""
        rows = {row["episode_key"]: row for row in self.iter_batch(items)}
        return [rows[spec.episode_key] for spec, _ in items]

    def iter_batch(self, items: list):
        """K episodes in lockstep: one policy call per round for every env that needs a chunk;
        yields each episode's row as it ends, so that a crash later in the batch loses only the
        episodes still running."""
        from bench.execution.episode import _phase

        # K envs live at once: the scene LRU must not close one that a batch-mate still steps
        self.slots = max(self.slots, len(items))
        states, emitted = [], set()

        def ended():
            for i, st in enumerate(states):
                if st.done and i not in emitted:
                    emitted.add(i)
                    yield st.row

        for slot, (spec, attempt) in enumerate(items):
            states.append(self.start(spec, attempt, slot))
            yield from ended()
        while True:
            pending = [st for st in states if st.obs is not None]
            if not pending:
                break
            try:
                if len(pending) == 1 or not self.policy.batched:
                    chunks = []
                    for st in pending:
                        tp = time.perf_counter()
                        chunks.append(_phase("policy", self.policy.act, st.obs))
                        dt = time.perf_counter() - tp
                        st.policy_s += dt
                        if st.log:
                            st.log.latency(dt)
                else:
                    tp = time.perf_counter()
                    chunks = _phase("policy", self.policy.act_batch, [st.obs for st in pending])
                    dt = time.perf_counter() - tp
                    for st in pending:  # each waited for the whole batched call
                        st.policy_s += dt
                        if st.log:
                            st.log.latency(dt)
                    try:  # a list of chunks, or an array [K, H, 7]
                        n = len(chunks)
                    except TypeError:
                        n = type(chunks).__name__
                    if n != len(pending):
                        raise EpisodeError("policy", f"act_batch returned {n} chunks for "
                                           f"{len(pending)} observations (one chunk per "
                                           "observation is needed)")
            except EpisodeError as e:
                for st in pending:
                    self.fail(st, e)
                yield from ended()
                continue
            for st, chunk in zip(pending, chunks):
                self.advance(st, chunk)
            yield from ended()

    def close(self):
        for env in self.envs.values():
            env.close()
        self.envs.clear()
        self.policy.close()


def die_with_parent(parent_pid: int | None) -> None:
    """Linux: have the kernel kill this process when its parent dies (a killed ``bench run``
    must not leave ~2 GB workers blocked on an inbox no one will write to)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(1)  # the parent died before the call above took effect


def worker_main(wid: int, args: dict, inbox, outbox) -> None:
    """Process entry point: build the worker, then answer specs until a None arrives. ``outbox``
    is this worker's own pipe to the parent (a Connection)."""
    try:
        _worker_main(wid, args, inbox, outbox)
    except KeyboardInterrupt:
        # Ctrl-C reaches the whole process group; the parent says what happened, once. Leave
        # at once and quietly: no traceback per worker, no GL finalisers after EGL is gone
        os._exit(130)


def _worker_main(wid: int, args: dict, inbox, outbox) -> None:
    die_with_parent(args.get("parent_pid"))
    os.environ.update(args.get("env", {}))
    try:
        factory = args.get("policy_factory")  # a live policy's (bench.execution.inprocess)
        worker = Worker(args["policy"], args["policy_config"], args["protocol"],
                        args.get("video_dir"), args.get("hard_reset", False),
                        args.get("render_every_step", False), wid,
                        policy=factory() if factory is not None else None,
                        traces_dir=args.get("traces_dir"), record_dir=args.get("record_dir"))
    except BenchError as e:
        outbox.send(("fatal", wid, str(e)))
        return
    except Exception as e:
        outbox.send(("fatal", wid, f"could not start the policy: {type(e).__name__}: {e}"))
        return
    try:
        ident = policy_identity(worker.policy)
    except Exception as e:
        outbox.send(("fatal", wid, f"could not describe the policy: {type(e).__name__}: {e}"))
        return
    from bench.sim.render import gl_info

    outbox.send(("ready", wid, {"pid": os.getpid(), "policy": ident, "gl": gl_info()}))
    while True:
        msg = inbox.get()
        if msg is None:
            break
        items = [(EpisodeSpec.from_dict(d), attempt) for d, attempt in msg]
        outbox.send(("start", wid, [s.episode_key for s, _ in items]))
        try:
            for row in worker.iter_batch(items):
                outbox.send(("row", wid, row))
        except RunStopped as e:  # the rows sent so far stand; the run stops
            outbox.send(("stop", wid, e.message))
            break
    worker.close()
