"""The published episode loop, in one screen, as a generator so K envs can run in lockstep.

Non-obvious behaviours:
- The first ``wait_steps`` steps send the no-op action while objects settle; the policy is not
  asked and success is not checked (as openpi and Fast-WAM do). They do not count in ``steps``.
- The policy returns a chunk; the first ``replan_steps`` rows are executed, then it is asked again.
  A shorter chunk is executed whole and the policy asked sooner (Fast-WAM's loop); the row is
  flagged ``short_chunk`` (the protocol's replan did not hold for it). With ``strict_chunks``
  (openpi's loop, which asserts the chunk has ``replan_steps`` rows and counts the episode it
  cannot finish as failed) the episode ends there, unsuccessful, as ``invalid_action``.
- Success is the env's ``done`` (the BDDL goal holds); ``steps`` counts policy-driven steps.
- Any exception is re-raised as EpisodeError tagged by phase, so the runner records an infra
  error instead of a policy failure; except a chunk with NaN or inf in it, which is the policy's
  own failure (upstream's loop counts an episode it cannot finish as failed): the episode ends
  there, unsuccessful, with ``ended=("invalid_action", why)`` in the outcome. So does a policy
  step after which the simulation is unstable (NaN state, MuJoCo's bad qacc/qpos/qvel: the
  policy drove it there; MuJoCo resets the scene and upstream's loop runs on to a failure), as
  ``ended=("sim_unstable", why)``; instability in the reset or the wait steps, before the
  policy acted, stays an infra error. A chunk of the wrong shape is a configuration error (the
  wrong policy for this env) and stays an error, loudly.
- Every outcome says how the episode ended (``end_reason``: ``success``, ``max_steps``,
  ``invalid_action``, ``sim_unstable``) and how much of the BDDL goal held: each predicate is
  evaluated on its own after the reset and after every step (``bench.sim.traces.GoalProbe``);
  ``goal_final`` is the fraction holding at the end, ``goal_best`` the most that held in any
  state the policy saw (from the first query's on, so not in the wait steps), ``goal_held``
  the predicates holding at the end.
- ``log`` (a ``bench.sim.traces.EpisodeLog``) is fed every step, query and goal truth; the
  caller that times the policy tells it each call's latency (``log.latency``) before sending
  the chunk. With a recording, the images of every query are rendered for it even where the
  policy reads none (the same pixels: a frame is a function of the step, not of who reads it).
"""

from __future__ import annotations

import collections
import time
import zlib

import numpy as np

from bench.core.errors import EpisodeError
from bench.core.vocab import NOOP_ACTION
from bench.sim.traces import GoalProbe, goal_columns
from policies.base import EpisodeInfo


def _phase(phase: str, fn, *args):
    try:
        return fn(*args)
    except EpisodeError:
        raise
    except Exception as e:  # every failure is tagged with where it happened
        raise EpisodeError(phase, f"{type(e).__name__}: {e}") from e


class InvalidAction(EpisodeError):
    """The policy's chunk holds NaN or inf: a failed episode, not an infra error."""


def check_chunk(chunk) -> np.ndarray:
    try:  # a dict, ragged rows, a CUDA tensor: the policy's output, not the worker, is wrong
        a = np.asarray(chunk, dtype=np.float64)
    except (TypeError, ValueError, RuntimeError) as e:
        raise EpisodeError("policy", f"action chunk must be a [k, 7] array of numbers, got "
                           f"{type(chunk).__name__} ({type(e).__name__}: {e})") from None
    if a.ndim == 1 and a.shape[0] == 7:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != 7 or a.shape[0] == 0:
        raise EpisodeError("policy", f"action chunk must have shape [k, 7], got {list(a.shape)}")
    if not np.isfinite(a).all():
        raise InvalidAction("policy", "action chunk contains NaN or inf")
    return a


def episode_steps(env, policy, spec, init_state, perturbations=(), recorder=None,
                  strict_chunks: bool = False, log=None):
    """Yields an observation whenever an action chunk is needed and expects it via ``send``.

    Returns (StopIteration.value) the outcome dict. ``policy`` is only used for ``reset`` and
    ``needs_images``; the caller evaluates it, alone or batched with other envs, and so the
    caller times it (``policy_s``): in lockstep, yield -> send also holds the other envs' steps.
    """
    t0 = time.perf_counter()
    obs, info = _phase("reset", env.reset, spec.seed,
                       {"init_state": init_state, "perturbations": perturbations,
                        "instruction": spec.instruction,
                        # image noise draws: a function of the scene (variant and seed), so
                        # variants that share a seed do not share one corruption stream
                        "frame_seed": [int(spec.draw_key, 16) % 2**63, 0x6672616D],
                        # fixture poses: per episode, as upstream's draws are, and the same for
                        # a perturbed episode as for its clean twin
                        "fixture_seed": [spec.seed, zlib.crc32(spec.task_suite.encode()),
                                         spec.task_id, spec.init_state]})
    instruction = info["instruction"]
    _phase("policy", policy.reset, EpisodeInfo(spec.episode_key, spec.task_suite, spec.task_id,
                                               instruction, spec.seed, spec.init_state))
    probe = _phase("reset", GoalProbe.of, env)  # None for an env without a BDDL goal
    names = probe.names if probe else []
    goal = {"now": _phase("reset", probe) if probe else None, "best": None}

    def seen() -> None:  # a state the policy saw (or the last): counts for goal_best
        if goal["now"] is not None and len(names):
            frac = float(np.mean(goal["now"]))
            goal["best"] = frac if goal["best"] is None else max(goal["best"], frac)

    if log:
        log.start(obs, names, goal["now"])
    noop = np.asarray(NOOP_ACTION)
    # a step is asked for images only if someone reads them after it (the recorder, the
    # recording, or the policy at the query that follows), so the steps in between render
    # nothing
    record_queries = bool(log) and log.wants_images
    query_images = (bool(policy.needs_images) or record_queries) and spec.max_steps > 0
    if recorder and spec.wait_steps == 0:  # the first frame the policy sees is the reset's
        recorder.add(_phase("render", env.images))
    t = 0  # env steps since the reset, the wait steps included

    def step(action, render: bool):
        nonlocal t
        try:
            out = _phase("step", env.step, action, render)
        except EpisodeError as e:
            if e.phase == "sim_unstable" and log:  # the step ran; its state is garbage: the
                log.step(action, {}, False, goal["now"])  # goal stays the last stable one's
            raise
        t += 1
        goal["now"] = _phase("step", probe) if probe else None
        if log:
            log.step(action, out[0], out[2], goal["now"])
        return out

    for i in range(spec.wait_steps):
        obs, *_ = step(noop, bool(recorder) or (query_images and i == spec.wait_steps - 1))
        if recorder:
            recorder.add(_phase("render", env.images))  # never raises: a side output
    plan: collections.deque = collections.deque()
    steps, success = 0, False
    short = None  # the fewest rows of a chunk shorter than replan_steps: replanned sooner

    def outcome(reason: str) -> dict:
        seen()
        return {"success": int(reason == "success"), "steps": steps,
                "instruction": instruction, "wall_s": round(time.perf_counter() - t0, 3),
                "short_chunk": short, "end_reason": reason,
                **goal_columns(names, goal["now"], goal["best"])}

    def ended(kind: str, why: str) -> dict:  # the policy's own failure: counted, and said why
        return {**outcome(kind), "ended": (kind, why)}
    while steps < spec.max_steps:
        if not plan:
            seen()
            images = None
            if policy.needs_images or record_queries:
                images = _phase("render", env.images)
                if policy.needs_images:
                    obs.update({f"{k}_image": v for k, v in images.items()})
            obs["episode_key"] = spec.episode_key
            try:
                chunk = check_chunk((yield obs))
            except InvalidAction as e:
                if log:
                    log.query(t, None, images if record_queries else None)
                return ended("invalid_action", e.message)
            if log:
                log.query(t, chunk, images if record_queries else None)
            if len(chunk) < spec.replan_steps:
                if strict_chunks:
                    return ended("invalid_action", f"the chunk has {len(chunk)} actions, fewer "
                                 f"than replan_steps {spec.replan_steps} (this protocol's loop "
                                 "asserts it; --replan-steps N replans sooner)")
                short = len(chunk) if short is None else min(short, len(chunk))
            plan.extend(chunk[: spec.replan_steps])
        action = plan.popleft()
        try:
            obs, _, done, _, _ = step(action, bool(recorder) or
                                      (query_images and not plan and steps + 1 < spec.max_steps))
        except EpisodeError as e:
            if e.phase != "sim_unstable":
                raise
            steps += 1
            return ended("sim_unstable", e.message)
        steps += 1
        if recorder:
            recorder.add(_phase("render", env.images))  # never raises: a side output
        if done:
            success = True
            break
    return outcome("success" if success else "max_steps")


def run_episode(env, policy, spec, init_state, perturbations=(), recorder=None,
                strict_chunks: bool = False, log=None) -> dict:
    gen = episode_steps(env, policy, spec, init_state, perturbations, recorder, strict_chunks,
                        log)
    policy_s = 0.0
    try:
        obs = next(gen)
        while True:
            tp = time.perf_counter()
            chunk = _phase("policy", policy.act, obs)
            dt = time.perf_counter() - tp
            policy_s += dt
            if log:
                log.latency(dt)
            obs = gen.send(chunk)
    except StopIteration as stop:
        return {**stop.value, "policy_s": round(policy_s, 3)}
