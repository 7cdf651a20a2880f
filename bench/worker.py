"""A worker: owns its GL context, its built scenes and one policy instance.

Runs in a spawned process (never forked once GL or torch is loaded). It receives specs one at a
time and answers each with exactly one row, ok or error; an exception never escapes an episode.
"""

from __future__ import annotations

import collections
import datetime
import os
import time
import zlib

import numpy as np

from bench.errors import BenchError, EpisodeError
from bench.spec import EpisodeSpec, canonical_json

MAX_SCENES = 2  # built envs kept per worker (LRU)


def spec_rng(spec: EpisodeSpec, name: str) -> np.random.Generator:
    """The generator of one perturbation in one episode: a function of the scene, never the policy."""
    return np.random.default_rng(np.random.SeedSequence(
        [int(spec.scene_key, 16) % 2**63, zlib.crc32(name.encode())]))


def base_row(spec: EpisodeSpec) -> dict:
    return {
        "episode_key": spec.episode_key, "scene_key": spec.scene_key, "policy": spec.policy,
        "suite": spec.suite, "task_suite": spec.task_suite, "task_id": spec.task_id,
        "task_name": spec.task_name, "instruction": spec.instruction, "dimension": spec.dimension,
        "variant": canonical_json(spec.variant), "level": spec.level, "fidelity": spec.fidelity,
        "difficulty": spec.difficulty, "flags": spec.flags, "init_state": spec.init_state,
        "seed": spec.seed, "max_steps": spec.max_steps,
    }


class Worker:
    def __init__(self, policy_name: str, policy_config: dict, protocol: str, video_dir=None,
                 hard_reset: bool = False, render_every_step: bool = False, wid: int = 0):
        from policies import make_policy

        self.policy = make_policy(policy_name, policy_config)
        self.protocol = protocol
        self.video_dir = video_dir
        self.hard_reset = hard_reset
        self.render_every_step = render_every_step
        self.wid = wid
        self.envs: collections.OrderedDict = collections.OrderedDict()
        self._init_cache: dict = {}

    def env_for(self, spec: EpisodeSpec):
        from bench.env import LiberoEnv

        key = (spec.scene, spec.image_size)
        if key in self.envs:
            self.envs.move_to_end(key)
            return self.envs[key]
        while len(self.envs) >= MAX_SCENES:
            _, old = self.envs.popitem(last=False)
            old.close()
        try:
            env = LiberoEnv(spec.scene, image_size=spec.image_size, hard_reset=self.hard_reset,
                            render_every_step=self.render_every_step)
        except Exception as e:
            raise EpisodeError("env_build", f"{type(e).__name__}: {e}") from e
        self.envs[key] = env
        return env

    def drop_env(self, spec: EpisodeSpec) -> None:
        env = self.envs.pop((spec.scene, spec.image_size), None)
        if env is not None:
            env.close()

    def init_state(self, spec: EpisodeSpec):
        from bench.suites import load_init_states

        if spec.init_states_file not in self._init_cache:
            self._init_cache = {spec.init_states_file: load_init_states(spec.init_states_file)}
        states = self._init_cache[spec.init_states_file]
        return states[spec.init_state] if states.ndim == 2 else states

    def perturbations(self, spec: EpisodeSpec) -> list:
        from perturbations import PERTURBATIONS

        out = []
        for name, params in spec.perturbations:
            p = PERTURBATIONS.get(name)(**params)
            out.append((p, p.sample(spec_rng(spec, name))))
        return out

    def run(self, spec: EpisodeSpec, attempt: int = 1) -> dict:
        from bench.episode import run_episode

        row = base_row(spec)
        row.update(attempt=attempt, protocol=self.protocol, worker=self.wid)
        t0 = time.perf_counter()
        recorder = None
        try:
            env = self.env_for(spec)
            try:
                perts = self.perturbations(spec)
            except BenchError:
                raise
            except Exception as e:
                raise EpisodeError("perturb", f"{type(e).__name__}: {e}") from e
            if perts:
                row["variant"] = canonical_json({p.name: r for p, r in perts})
                levels = [p.level(r) for p, r in perts if p.level(r) is not None]
                row["level"] = max(levels) if levels else spec.level
            if self.video_dir:
                from bench.video import Recorder

                recorder = Recorder(self.video_dir, spec)
            out = run_episode(env, self.policy, spec, self.init_state(spec), perts, recorder)
            row.update(out, status="ok", error="")
            if recorder:
                recorder.close(bool(out["success"]))
        except (EpisodeError, BenchError) as e:
            phase = getattr(e, "phase", "config")
            if phase in ("env_build", "reset", "step", "render", "sim_unstable"):
                self.drop_env(spec)
            row.update(status="error", error=str(e)[:500], success="", steps="",
                       wall_s=round(time.perf_counter() - t0, 3))
            if recorder:
                recorder.abort()
        row["finished_at"] = datetime.datetime.now(datetime.timezone.utc).isoformat(
            timespec="seconds")
        return row

    def close(self):
        for env in self.envs.values():
            env.close()
        self.envs.clear()
        self.policy.close()


def worker_main(wid: int, args: dict, inbox, outbox) -> None:
    """Process entry point: build the worker, then answer specs until a None arrives."""
    os.environ.update(args.get("env", {}))
    try:
        worker = Worker(args["policy"], args["policy_config"], args["protocol"],
                        args.get("video_dir"), args.get("hard_reset", False),
                        args.get("render_every_step", False), wid)
    except BenchError as e:
        outbox.put(("fatal", wid, str(e)))
        return
    except Exception as e:
        outbox.put(("fatal", wid, f"could not start the policy: {type(e).__name__}: {e}"))
        return
    outbox.put(("ready", wid, os.getpid()))
    while True:
        msg = inbox.get()
        if msg is None:
            break
        spec_dict, attempt = msg
        spec = EpisodeSpec.from_dict(spec_dict)
        outbox.put(("start", wid, spec.episode_key))
        outbox.put(("row", wid, worker.run(spec, attempt)))
    worker.close()
