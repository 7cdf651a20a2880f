"""libero_bench/LIBERO-v0: a registered gymnasium env whose episodes are bench run's, frame for
frame, on the real simulator; gymnasium's own checker; one-line argument errors; the Perturb
wrapper; LIBERO-Plus variants by name."""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest

import bench
from bench.envs import ENV_ID, EnvArgumentError, Perturb
from policies.base import Policy
from tests.helpers import rows, run_bench

gymnasium.register_envs(bench)

#: a fixed action sequence (the stand-in's chunks, and the gym side's steps)
ACTIONS = np.random.default_rng(3).uniform(-0.6, 0.6, size=(64, 7))
ACTIONS[:, 6] = np.where(np.arange(64) % 6 < 3, -1.0, 1.0)
TINY = dict(image_size=64, max_steps=8, wait_steps=2)
PROPRIO = ("eef_pos", "eef_quat", "gripper_qpos", "joint_pos")


class RecordingPolicy(Policy):
    """Returns ACTIONS in chunks of ``chunk`` rows and saves every observation it is given
    (images and proprio) to ``record``/NNN.npz: what a policy saw in ``bench run``."""

    name = "recording"

    def __init__(self, record: str, chunk: int = 2):
        super().__init__(record=record, chunk=int(chunk))
        self.record, self.chunk, self.n = Path(record), int(chunk), 0

    def act(self, obs):
        np.savez(self.record / f"{self.n:03d}.npz",
                 **{k: obs[k] for k in ("agentview_image", "wrist_image", *PROPRIO)})
        chunk = ACTIONS[self.n * self.chunk:(self.n + 1) * self.chunk]
        self.n += 1
        return chunk


def test_make_registers_the_env_and_plans_bench_runs_spec():
    from bench import api

    env = gymnasium.make(ENV_ID, suite="libero_spatial", task=0, init_state=1,
                         perturb=["camera:level=3"], image_size=64)
    base = env.unwrapped
    assert isinstance(base, gymnasium.Env) and base.render_mode is None
    space = env.observation_space
    assert space["agentview_image"] == gymnasium.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    assert space["wrist_image"].shape == (64, 64, 3)
    assert {k: space[k].shape for k in PROPRIO} == {
        "eef_pos": (3,), "eef_quat": (4,), "gripper_qpos": (2,), "joint_pos": (7,)}
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (7,), np.float32)
    # the spec bench run plans for the same values (its policy aside), openpi's limits
    planned = api.plan("noop", "libero_spatial", tasks=[0], episodes_per_task=2,
                       perturb=["camera:level=3"], image_size=64)[1]
    spec = base.episode_spec
    assert dataclasses.replace(spec, policy="noop", policy_config={}) == planned
    assert (spec.seed, spec.max_steps, spec.wait_steps) == (7, 220, 10)
    # the module: prefix imports bench itself
    other = gymnasium.make("bench:" + ENV_ID, suite="libero_10", task=2, protocol="fastwam")
    assert (other.unwrapped.episode_spec.max_steps, other.unwrapped.episode_spec.seed) == (700, 42)
    env.close()
    other.close()


@pytest.mark.parametrize("kw, msg", [
    (dict(suite="libero_99"), "suite requires one of libero_spatial"),
    (dict(suite="libero_plus"), "without liberoplus_variant"),
    (dict(task=10), "task requires an int in 0..9 (libero_spatial has 10 tasks), got 10"),
    (dict(init_state=50), "init_state requires an int in 0..49, got 50"),
    (dict(seed=-1), "seed requires an int in 0..4294967295, got -1"),
    (dict(image_size=8), "image_size requires an int in 16..1024, got 8"),
    (dict(protocol="pi0"), "protocol requires one of openpi, fastwam, got 'pi0'"),
    (dict(render_mode="ansi"), "render_mode requires None or 'rgb_array', got 'ansi'"),
    (dict(perturb=["camra:level=3"]), "Unknown perturbation 'camra'"),
    (dict(perturb=["camera:level=9"]), "perturb: "),
    (dict(perturb=[3]), "perturb requires 'name:key=value,...' strings or (name, params) pairs"),
    (dict(liberoplus_variant="no_such_variant"), "liberoplus_variant requires an official"),
    (dict(liberoplus_variant="x", task=1), "task requires a LIBERO suite"),
    (dict(liberoplus_variant="x", suite="libero_goal"), "liberoplus_variant requires "
                                                        "suite='libero_plus'"),
    (dict(prompt_source="clean"), "prompt_source requires liberoplus_variant"),
])
@pytest.mark.filterwarnings("ignore:.*render_mode='ansi'")  # gymnasium.make's own note
def test_bad_arguments_are_one_line_errors(kw, msg):
    with pytest.raises(EnvArgumentError) as e:
        gymnasium.make(ENV_ID, **kw)
    assert msg in str(e.value) and "\n" not in str(e.value)
    assert isinstance(e.value, ValueError)


def test_perturb_wrapper_is_the_perturb_argument():
    plain = gymnasium.make(ENV_ID, task=3, init_state=2, seed=11, image_size=64)
    wrapped = Perturb(Perturb(plain, "camera:level=3"), ("noise", {"level": 2}))
    made = gymnasium.make(ENV_ID, task=3, init_state=2, seed=11, image_size=64,
                          perturb=["camera:level=3", "noise:level=2"])
    assert wrapped.unwrapped.episode_spec == made.unwrapped.episode_spec
    assert wrapped.unwrapped.episode_spec.dimension == "camera+noise"
    with pytest.raises(EnvArgumentError, match="given more than once"):
        Perturb(wrapped, "camera:level=1")
    with pytest.raises(EnvArgumentError, match="Perturb requires at least one"):
        Perturb(made)
    with pytest.raises(EnvArgumentError, match="Perturb requires a libero_bench/LIBERO-v0 env"):
        Perturb(gymnasium.make("CartPole-v1"), "camera:level=3")
    for env in (wrapped, made):
        env.close()


def test_frames_and_trajectory_are_bench_runs(tmp_path):
    """One perturbed episode: what a recording policy saw in `bench run` (a real run, spawned
    worker and all) is what the gym env gives after reset and after each step it queried at,
    for the same actions; the outcome and step count too."""
    record = tmp_path / "seen"
    record.mkdir()
    out = tmp_path / "run"
    run_bench("run", "--policy", "tests.test_gym_env:RecordingPolicy", "--policy-arg",
              f"record={record}", "--policy-arg", "chunk=2", "--suite", "libero_spatial",
              "--tasks", "0", "--episodes-per-task", "1", "--image-size", "64", "--max-steps",
              "8", "--wait-steps", "2", "--replan-steps", "2", "--perturb", "camera:level=3",
              "--perturb", "noise:level=2", "--quiet", "--out", str(out), check=True)
    (row,) = rows(out)
    seen = [np.load(p) for p in sorted(record.glob("*.npz"))]
    assert row["status"] == "ok" and row["steps"] == "8" and len(seen) == 4

    # through the wrapper: the same spec as --perturb camera... --perturb noise...
    env = Perturb(gymnasium.make(ENV_ID, suite="libero_spatial", task=0, init_state=0, **TINY),
                  "camera:level=3", "noise:level=2")
    obs, info = env.reset(seed=7)
    assert info["scene_key"] == row["scene_key"] and info["variant"] == json.loads(row["variant"])
    got, eef = [obs], [obs["eef_pos"]]
    for t in range(8):
        obs, reward, terminated, truncated, info = env.step(ACTIONS[t])
        eef.append(obs["eef_pos"])
        if t % 2 == 1 and t < 7:
            got.append(obs)
    assert truncated and not terminated and reward == 0.0 and info["steps"] == 8
    assert int(row["success"]) == 0
    for q, (mine, theirs) in enumerate(zip(got, seen)):
        for k in ("agentview_image", "wrist_image", *PROPRIO):
            assert np.array_equal(mine[k], theirs[k]), f"query {q}: {k} differs"
    # a reset replays the episode: the whole trajectory, step for step
    obs, _ = env.reset()
    again = [obs["eef_pos"]] + [env.step(ACTIONS[t])[0]["eef_pos"] for t in range(8)]
    assert np.array_equal(np.array(eef), np.array(again))
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(ACTIONS[0])
    env.close()


def test_gymnasium_check_env_passes():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make(ENV_ID, image_size=64, max_steps=4, wait_steps=2,
                         render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught if "WARN" in str(w.message)] == []
    frame = env.unwrapped.render()  # the agentview frame of the last step
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    env.close()


def test_a_liberoplus_variant_by_name_is_bench_runs_spec():
    from bench import api
    from bench.suites.liberoplus import variants

    by_dim = {}
    for v in variants(("libero_object",)):
        by_dim.setdefault(v["dimension"], v)
    for dim in ("camera", "robot", "language", "noise", "layout"):
        v = by_dim[dim]
        env = gymnasium.make(ENV_ID, liberoplus_variant=v["name"], image_size=64)
        spec = env.unwrapped.episode_spec
        planned = [s for s in api.plan("noop", "libero_plus", task_suites="libero_object",
                                       dimensions=dim, image_size=64)
                   if s.task_name == v["name"]]
        assert [dataclasses.replace(spec, policy="noop", policy_config={})] == planned, dim
        env.close()
    # one of them on the real scene: upstream's prompt, its noise on the frames
    env = gymnasium.make(ENV_ID, liberoplus_variant=by_dim["noise"]["name"], image_size=64,
                         max_steps=2, wait_steps=1)
    obs, info = env.reset()
    assert info["dimension"] == "noise" and info["suite"] == "libero_plus"
    assert info["instruction"] == env.unwrapped.episode_spec.instruction
    assert "noise" in info["instruction"]  # prompt_source=official: the variant's tag leaks in
    assert obs["agentview_image"].shape == (64, 64, 3)
    obs, reward, terminated, truncated, info = env.step(np.zeros(7))
    assert not truncated and info["steps"] == 1
    env.close()
