"""Per-step traces: one compressed npz per episode, ``traces/<episode_key>.npz`` in the run dir.

A trace holds what the episode did, step by step: the executed actions, each query's whole
chunk and its latency, the proprio state, the truth of each BDDL goal predicate and ``done``.
docs/traces.md is its schema; ``load(run_dir, key)`` reads one back.

``EpisodeLog`` collects an episode's steps (the episode loop feeds it) and, once the episode
ends, writes its trace and, with ``--record rerun``, its rerun recording (``bench.sim.recording``).
It is a side output, as a video is: nothing it does raises into the episode. A failed write
(the folder cannot be written, the disk is full) is returned by ``close`` and the row is flagged
``trace_lost`` (or ``recording_lost``); the episode's outcome stands. Files are written under
``<dir>/.partial/``, fsynced, then renamed to their final name, one per episode key (a retry's
rename replaces an earlier attempt's file); what a killed worker leaves in ``.partial`` is
swept at the end of the run (``sweep_partials``).

``GoalProbe`` evaluates each predicate of the scene's BDDL goal on its own, as LIBERO's
``_check_success`` does for their conjunction (``parsed_problem["goal_state"]``,
``_eval_predicate``): a few microseconds a step, next to a step's milliseconds.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import re
import sys
from pathlib import Path

import numpy as np

from bench.core.errors import BenchError

SCHEMA_VERSION = 1
TRACES = "traces"  # the run dir's folder of traces
PARTIAL = ".partial"
ACTION_DIM = 7
#: per-state proprio arrays: (name in the trace, key in the observation, width)
PROPRIO = (("eef_pos", "eef_pos", 3), ("eef_quat", "eef_quat", 4),
           ("gripper_qpos", "gripper_qpos", 2), ("joint_pos", "joint_pos", 7))
_KEY = re.compile(r"^[0-9a-f]{16}$")


def predicate_name(state) -> str:
    """``['on', 'akita_black_bowl_1', 'plate_1']`` -> ``On(akita_black_bowl_1,plate_1)``, as
    the BDDL file writes the predicate."""
    name, *args = (str(x) for x in state)
    return f"{name[:1].upper()}{name[1:]}({','.join(args)})"


class GoalProbe:
    """The truth of each predicate of a LIBERO scene's goal, now (see the module docstring)."""

    def __init__(self, env):
        self._env = env
        self.states = [list(s) for s in env.robosuite_env.parsed_problem["goal_state"]]
        self.names = [predicate_name(s) for s in self.states]

    @classmethod
    def of(cls, env) -> GoalProbe | None:
        """The probe of a LIBERO env; None for an env without a BDDL goal (a test double)."""
        inner = getattr(env, "robosuite_env", None)
        if inner is None or not hasattr(inner, "_eval_predicate"):
            return None
        return cls(env)

    def __call__(self) -> np.ndarray:
        e = self._env.robosuite_env
        return np.array([bool(e._eval_predicate(s)) for s in self.states], dtype=bool)


def goal_columns(names: list[str], final, best: float | None) -> dict:
    """A row's goal progress: the fraction of the goal's predicates holding at the end
    (``goal_final``), the most that held at any step the policy drove (``goal_best``) and
    the ones holding at the end, ``;``-joined (``goal_held``). Empty without a goal."""
    if final is None or not len(names):
        return {"goal_final": "", "goal_best": "", "goal_held": ""}
    frac = float(np.mean(final))
    return {"goal_final": frac, "goal_best": max(frac, best if best is not None else frac),
            "goal_held": ";".join(n for n, held in zip(names, final) if held)}


# --- writing: .partial, fsync, rename ---------------------------------------------------------
def trace_name(key: str) -> str:
    return f"{key}.npz"


def write_durable(folder, name: str, data: bytes) -> str | None:
    """Write ``data`` as ``folder/name`` by way of ``folder/.partial/name``, fsynced before the
    rename; returns why it was lost, or None."""
    folder = Path(folder)
    tmp = folder / PARTIAL / name
    try:
        tmp.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, folder / name)
        return None
    except OSError as e:
        _unlink(tmp)
        return f"{type(e).__name__}: {e}"


def publish(folder, name: str, data: bytes) -> str | None:
    """A side output recorded elsewhere (a Ray actor's node), saved under its final name in the
    run dir as ``write_durable`` does; returns why it was lost, or None."""
    return write_durable(folder, name, data)


def _unlink(path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def sweep_partials(run_dir, specs) -> None:
    """Remove the unfinished traces and recordings of ``specs`` from ``traces/.partial`` and
    ``recordings/.partial``, once no worker writes them (a worker killed mid-write, a driver
    killed between a Ray file's write and its rename). Only these episodes' files, never the
    folder: a sibling shard may be writing its own there."""
    from bench.sim.recording import RECORDINGS, recording_name

    for sub, name_of in ((TRACES, trace_name), (RECORDINGS, recording_name)):
        part = Path(run_dir) / sub / PARTIAL
        try:
            names = set(os.listdir(part))
        except OSError:
            continue
        for spec in specs:
            if name_of(spec.episode_key) in names:
                _unlink(part / name_of(spec.episode_key))


# --- collecting an episode ----------------------------------------------------------------
class EpisodeLog:
    """One episode's steps, queries and goal truth, written as its trace (``traces_dir``) and
    rerun recording (``recording_dir``) when it ends. Never raises (see the module docstring)."""

    def __init__(self, spec, traces_dir=None, recording_dir=None, attempt: int = 1):
        self.spec, self.attempt = spec, int(attempt)
        self.traces_dir = Path(traces_dir) if traces_dir else None
        self.recording = None
        self.lost: str | None = None  # why nothing of this episode can be written, once it is
        self.actions: list = []
        self.done: list = []
        self.states: dict[str, list] = {name: [] for name, _, _ in PROPRIO}
        self.goal: list = []
        self.goal_names: list[str] = []
        self.query_step: list[int] = []
        self.latency_s: list[float] = []
        self.chunks: list = []
        self._latency = math.nan  # the caller's timing of the call that answers the next query
        if recording_dir:
            try:
                from bench.sim.recording import Recording

                self.recording = Recording(recording_dir, spec)
            except Exception as e:  # noqa: BLE001 - rerun missing or broken: lost, said so
                self.recording = _LostRecording(f"{type(e).__name__}: {e}")

    @property
    def wants_images(self) -> bool:
        """The camera images at each query are recorded (rendered even for an image-free
        policy)."""
        return self.recording is not None and not self.recording.lost

    def _guard(fn):  # a decorator of this class's methods
        def wrapped(self, *args):
            if self.lost:
                return
            try:
                fn(self, *args)
            except Exception as e:  # noqa: BLE001 - a side output never fails the episode
                self.lost = f"{type(e).__name__}: {e}"
        return wrapped

    @_guard
    def start(self, obs: dict, goal_names: list[str], truth) -> None:
        """The state after the reset (row 0 of the per-state arrays)."""
        self.goal_names = list(goal_names)
        self._state(obs, truth)

    @_guard
    def latency(self, seconds: float) -> None:
        """The wall time of the policy call that answers the coming query."""
        self._latency = float(seconds)

    @_guard
    def query(self, t: int, chunk, images=None) -> None:
        """A query after ``t`` env steps, answered with ``chunk`` (None: refused as invalid),
        on the camera images the policy saw (for the recording)."""
        self.query_step.append(int(t))
        self.latency_s.append(self._latency)
        self._latency = math.nan
        c = np.zeros((0, ACTION_DIM), np.float32) if chunk is None else \
            np.asarray(chunk, dtype=np.float32).reshape(-1, ACTION_DIM)
        self.chunks.append(c)
        if images is not None and self.recording is not None:
            self.recording.frame(t, images)

    @_guard
    def step(self, action, obs: dict, done: bool, truth) -> None:
        """One env step: the action executed, the state after it, its ``done``."""
        self.actions.append(np.asarray(action, dtype=np.float64).reshape(ACTION_DIM))
        self.done.append(bool(done))
        self._state(obs, truth)

    def _state(self, obs: dict, truth) -> None:
        for name, key, width in PROPRIO:
            v = obs.get(key)
            self.states[name].append(np.full(width, np.nan, np.float32) if v is None
                                     else np.asarray(v, dtype=np.float32).reshape(width))
        self.goal.append(np.zeros(len(self.goal_names), bool) if truth is None
                         else np.asarray(truth, dtype=bool).reshape(len(self.goal_names)))

    def arrays(self, outcome: dict) -> dict[str, np.ndarray]:
        """The trace's arrays (docs/traces.md)."""
        t = len(self.actions)
        lengths = [len(c) for c in self.chunks]
        out = {
            "schema_version": np.array(SCHEMA_VERSION, np.int32),
            "episode_key": np.array(self.spec.episode_key),
            "attempt": np.array(self.attempt, np.int32),
            "wait_steps": np.array(min(self.spec.wait_steps, t), np.int32),
            "replan_steps": np.array(self.spec.replan_steps, np.int32),
            "success": np.array(bool(outcome.get("success")), bool),
            "end_reason": np.array(str(outcome.get("end_reason") or "")),
            "action": np.array(self.actions, np.float64).reshape(t, ACTION_DIM),
            "done": np.array(self.done, bool).reshape(t),
            "goal": np.array(self.goal, bool).reshape(t + 1, len(self.goal_names)),
            "goal_names": np.array(self.goal_names, dtype=str).reshape(len(self.goal_names)),
            "query_step": np.array(self.query_step, np.int32),
            "latency_s": np.array(self.latency_s, np.float64),
            "chunk_offsets": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            "chunk_actions": (np.concatenate(self.chunks) if self.chunks
                              else np.zeros((0, ACTION_DIM))).astype(np.float32),
        }
        for name, _, width in PROPRIO:
            out[name] = np.array(self.states[name], np.float32).reshape(t + 1, width)
        return out

    def close(self, outcome: dict, realised: str = "") -> dict[str, str]:
        """Write the trace and the recording; returns ``{flag: why}`` for each one lost
        (``trace_lost``, ``recording_lost``), empty when all were written. ``realised``: the
        perturbations' realised parameters (the row's ``variant``), for the recording."""
        lost: dict[str, str] = {}
        arrays = None
        if not self.lost:
            try:
                arrays = self.arrays(outcome)
            except Exception as e:  # noqa: BLE001
                self.lost = f"{type(e).__name__}: {e}"
        if self.traces_dir is not None:
            why = self.lost
            if arrays is not None:
                try:
                    buf = io.BytesIO()
                    np.savez_compressed(buf, **arrays)
                    why = write_durable(self.traces_dir, trace_name(self.spec.episode_key),
                                        buf.getvalue())
                except Exception as e:  # noqa: BLE001
                    why = f"{type(e).__name__}: {e}"
            if why:
                lost["trace_lost"] = why
        if self.recording is not None:
            why = self.lost or self.recording.lost
            if not why:
                why = self.recording.write(arrays, outcome, realised)
            if why:
                lost["recording_lost"] = why
        return lost

    def abort(self) -> None:
        """The episode errored: no trace or recording stands for it (an earlier attempt's, left
        by a run killed between its rename and its row, goes too)."""
        if self.traces_dir is not None:
            _unlink(self.traces_dir / PARTIAL / trace_name(self.spec.episode_key))
            _unlink(self.traces_dir / trace_name(self.spec.episode_key))
        if self.recording is not None:
            self.recording.abort()


class _LostRecording:
    """A recording that could not start (rerun cannot be imported): lost from the start."""

    def __init__(self, why: str):
        self.lost = why

    def frame(self, t, images) -> None:
        pass

    def abort(self) -> None:
        pass


def side_lost(row: dict, lost: dict[str, str]) -> None:
    """Flag the row with each lost side output and say why, once per file."""
    for flag, why in lost.items():
        row["flags"] = ";".join(filter(None, [row.get("flags"), flag]))
        what = flag.removesuffix("_lost")
        print(f"warning: {what} of {row['episode_key']} not saved: {why}", file=sys.stderr)


# --- reading ----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Trace:
    """One episode's trace (docs/traces.md): T env steps (the first ``wait_steps`` of them the
    settle steps), T + 1 states (row 0 after the reset), Q queries, P goal predicates."""

    episode_key: str
    attempt: int
    wait_steps: int
    replan_steps: int
    success: bool
    end_reason: str
    action: np.ndarray  # float64 [T, 7]
    done: np.ndarray  # bool [T]
    eef_pos: np.ndarray  # float32 [T + 1, 3], m
    eef_quat: np.ndarray  # float32 [T + 1, 4], xyzw
    gripper_qpos: np.ndarray  # float32 [T + 1, 2], m
    joint_pos: np.ndarray  # float32 [T + 1, 7], rad
    goal: np.ndarray  # bool [T + 1, P]
    goal_names: list[str]
    query_step: np.ndarray  # int32 [Q]
    latency_s: np.ndarray  # float64 [Q], s
    chunk_offsets: np.ndarray  # int64 [Q + 1]
    chunk_actions: np.ndarray  # float32 [sum of chunk lengths, 7]

    @property
    def steps(self) -> int:
        """Policy-driven steps (the row's ``steps``)."""
        return len(self.action) - self.wait_steps

    def chunk(self, q: int) -> np.ndarray:
        """Query ``q``'s whole chunk, [k, 7]."""
        return self.chunk_actions[self.chunk_offsets[q]:self.chunk_offsets[q + 1]]

    @property
    def goal_fraction(self) -> np.ndarray:
        """float [T + 1]: the fraction of the goal's predicates holding in each state."""
        return self.goal.mean(axis=1) if self.goal.shape[1] else np.zeros(len(self.goal))


def trace_path(run_dir, key: str) -> Path:
    if not isinstance(key, str) or not _KEY.match(key):
        raise BenchError(f"{key!r} is not an episode key (16 hex digits, the rows' "
                         "episode_key)")
    return Path(run_dir) / TRACES / trace_name(key)


def load(run_dir, key: str) -> Trace:
    """The trace of episode ``key`` in ``run_dir`` (a one-line BenchError if there is none)."""
    path = trace_path(run_dir, key)
    if not path.is_file():
        raise BenchError(f"no trace of episode {key} in {Path(run_dir)}: {path} does not exist "
                         "(traces are written unless the run had --no-traces; an errored "
                         "episode has none)")
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError) as e:
        raise BenchError(f"{path} is not a readable trace ({type(e).__name__}: {e})") from None
    version = int(d.get("schema_version", -1))
    if version != SCHEMA_VERSION:
        raise BenchError(f"{path} has trace schema {version}; this version reads "
                         f"{SCHEMA_VERSION}")
    scalars = {"episode_key": str, "attempt": int, "wait_steps": int, "replan_steps": int,
               "success": bool, "end_reason": str}
    fields = {f.name for f in dataclasses.fields(Trace)}
    out = {k: (scalars[k](d[k][()]) if k in scalars else d[k]) for k in fields
           if k != "goal_names"}
    out["goal_names"] = [str(x) for x in d["goal_names"]]
    return Trace(**out)
