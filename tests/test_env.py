"""The env wrapper on the real simulator: observations, orientation, reset, render on demand."""

import numpy as np
import pytest

from bench.core.errors import EpisodeError

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def init_states(spatial_task0):
    from bench.sim.libero import load_init_states

    return load_init_states(spatial_task0.init_states_file)


def test_observation_schema(libero_env, spatial_task0, init_states):
    obs, info = libero_env.reset(seed=0, options={"init_state": init_states[0],
                                                  "instruction": spatial_task0.language})
    assert obs["instruction"] == spatial_task0.language == info["instruction"]
    assert obs["eef_pos"].shape == (3,) and obs["eef_quat"].shape == (4,)
    assert obs["gripper_qpos"].shape == (2,) and obs["joint_pos"].shape == (7,)
    assert np.linalg.norm(obs["eef_quat"]) == pytest.approx(1.0, abs=1e-6)
    imgs = libero_env.images()
    for k in ("agentview", "wrist"):
        assert imgs[k].shape == (64, 64, 3) and imgs[k].dtype == np.uint8
        assert imgs[k].std() > 5  # a real scene, not a blank frame


def test_images_are_rotated_180_once(libero_env, init_states):
    libero_env.reset(seed=0, options={"init_state": init_states[0]})
    imgs = libero_env.images()
    raw = libero_env.sim.render(camera_name="agentview", width=64, height=64)
    assert np.array_equal(imgs["agentview"], raw[::-1, ::-1])
    raw_w = libero_env.sim.render(camera_name="robot0_eye_in_hand", width=64, height=64)
    assert np.array_equal(imgs["wrist"], raw_w[::-1, ::-1])
    # Upright: the table (bright, low texture variance) fills the bottom rows; raw has it on top.
    assert imgs["agentview"][-8:].mean() != pytest.approx(raw[-8:].mean(), abs=1.0)


def test_init_state_sets_the_scene_and_soft_reset_does_not_leak(libero_env, init_states):
    o1, _ = libero_env.reset(seed=0, options={"init_state": init_states[0]})
    q1 = libero_env.data.qpos.copy()
    im1 = libero_env.images()["agentview"]
    for _ in range(5):
        libero_env.step([0.5, 0.3, -0.2, 0, 0, 0, 1])
    assert not np.allclose(libero_env.data.qpos, q1)
    o2, _ = libero_env.reset(seed=0, options={"init_state": init_states[0]})
    assert np.array_equal(libero_env.data.qpos, q1)
    assert np.array_equal(o1["eef_pos"], o2["eef_pos"])
    assert np.array_equal(libero_env.images()["agentview"], im1)
    libero_env.reset(seed=0, options={"init_state": init_states[1]})
    assert not np.allclose(libero_env.data.qpos, q1)


def test_steps_render_nothing(libero_env, init_states):
    libero_env.reset(seed=0, options={"init_state": init_states[0]})
    n = libero_env.frames_rendered
    for _ in range(3):
        obs, r, term, trunc, info = libero_env.step([0, 0, 0, 0, 0, 0, -1])
    assert libero_env.frames_rendered == n and "agentview_image" not in obs
    assert term is False and trunc is False


@pytest.mark.parametrize("task_id", [0, 4])  # task 4 has fixtures (a cabinet) LIBERO re-places
def test_soft_reset_matches_hard_reset(task_id):
    """Cheap reset keeps outcomes: a fixed action sequence gives the same trajectory, on the first
    episode of a fresh env and after a previous one."""
    from bench.sim.env import LiberoEnv
    from bench.sim.libero import load_init_states, suite_tasks

    task = suite_tasks("libero_spatial")[task_id]
    init = load_init_states(task.init_states_file)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(25, 7))
    trajs, fixtures = {}, {}
    for hard in (True, False):
        env = LiberoEnv(task.bddl_file, image_size=32, hard_reset=hard)
        for ep in range(2):
            env.reset(seed=7 + ep, options={"init_state": init[ep]})
            fixtures[hard, ep] = env.model.body_pos.copy()
            trajs[hard, ep] = np.array([env.step(a)[0]["joint_pos"] for a in actions])
        env.close()
    for ep in range(2):
        divergence = np.abs(trajs[True, ep] - trajs[False, ep]).max()
        print(f"task {task_id} episode {ep}: soft vs hard reset, max joint divergence over 25 "
              f"steps = {divergence:.3e} rad")
        assert divergence == 0.0
        assert np.array_equal(fixtures[True, ep], fixtures[False, ep])


def test_a_lit_stove_does_not_drift_its_burners_visibility_across_soft_resets():
    """robosuite hides a site at reset by negating its alpha; LIBERO shows a lit burner with
    1 - alpha. Without restoring site_rgba, each soft reset after the stove was lit pushed the
    burner's alpha one further from a fresh scene's (-1, then -2, ...); a hard reset rebuilds it."""
    from bench.sim.env import LiberoEnv
    from bench.sim.libero import load_init_states, suite_tasks

    task = suite_tasks("libero_goal")[7]  # "turn on the stove"
    init = load_init_states(task.init_states_file)
    env = LiberoEnv(task.bddl_file, image_size=32)
    try:
        env.reset(seed=7, options={"init_state": init[0]})
        fresh = env.model.site_rgba.copy()
        e = env.robosuite_env
        for j in e.get_object("flat_stove_1").joints:  # turn the knob: the burner lights
            e.sim.data.qpos[e.sim.model.get_joint_qpos_addr(j)] = 1.0
        env.step([0, 0, 0, 0, 0, 0, -1])
        assert not np.array_equal(env.model.site_rgba, fresh)  # lit: the burner shows
        env.reset(seed=7, options={"init_state": init[0]})
        assert np.array_equal(env.model.site_rgba, fresh)
    finally:
        env.close()


def test_two_envs_in_one_process_render_their_own_scene(libero_env, init_states):
    """robosuite renders into the last-made-current GL context; the wrapper makes its own current."""
    from bench.sim.env import LiberoEnv
    from bench.sim.libero import load_init_states, suite_tasks

    libero_env.reset(seed=0, options={"init_state": init_states[0]})
    alone = libero_env.images()["agentview"]
    other_task = suite_tasks("libero_goal")[0]
    other = LiberoEnv(other_task.bddl_file, image_size=64)
    try:
        other.reset(seed=0, options={"init_state": load_init_states(other_task.init_states_file)[0]})
        theirs = other.images()["agentview"]
        assert np.array_equal(libero_env.images()["agentview"], alone)
        assert np.array_equal(other.images()["agentview"], theirs)
        assert not np.array_equal(alone, theirs)
    finally:
        other.close()
    assert np.array_equal(libero_env.images()["agentview"], alone)


def test_robot_liberoplus_mode_survives_a_hard_reset(spatial_task0, init_states):
    """A hard reset rebuilds the robot from its config: the perturbation must reach both."""
    from bench.sim.env import LiberoEnv
    from perturbations.robot import RobotPerturbation

    p = RobotPerturbation(index=250, mode="liberoplus")
    realised = p.sample(np.random.default_rng(0))
    actions = np.zeros((15, 7))
    trajs = {}
    for hard in (True, False):
        env = LiberoEnv(spatial_task0.bddl_file, image_size=32, hard_reset=hard)
        for perturbed in (True, False):  # the clean episode after must be clean again
            env.reset(seed=1, options={"init_state": init_states[0],
                                       "perturbations": [(p, realised)] if perturbed else []})
            trajs[hard, perturbed] = np.array([env.step(a)[0]["joint_pos"] for a in actions])
        env.close()
    assert np.array_equal(trajs[True, True], trajs[False, True])
    assert np.array_equal(trajs[True, False], trajs[False, False])
    assert np.abs(trajs[True, True] - trajs[True, False]).max() > 1e-3


def test_observations_sample_at_upstreams_substep(libero_env, init_states):
    """openpi's and Fast-WAM's loops call reset() then set_init_state(): two forced observable
    updates. The harness's reset must leave the observables' clocks where those leave them, so
    each camera and proprio observable samples on the same substep of every step as upstream's
    (one substep later than it did when reset() forced a third update)."""
    up = libero_env.robosuite_env
    a = np.array([0.3, -0.2, 0.1, 0.0, 0.0, 0.1, -1.0])

    def eef_after_steps(reset):
        reset()
        clocks = {k: o._time_since_last_sample for k, o in up._observables.items()}
        for _ in range(3):
            obs, *_ = up.step(a)
        return clocks, obs["robot0_eef_pos"].copy()

    def upstream():
        libero_env._env.reset()
        libero_env._env.set_init_state(init_states[0])

    want_clocks, want_eef = eef_after_steps(upstream)
    got_clocks, got_eef = eef_after_steps(
        lambda: libero_env.reset(seed=0, options={"init_state": init_states[0]}))
    assert got_clocks == want_clocks and set(want_clocks.values()) == {0.004}
    np.testing.assert_array_equal(got_eef, want_eef)


def test_fixtures_vary_by_episode_and_follow_the_fixture_seed():
    """libero_spatial task 4's cabinet: LIBERO re-samples it on every reset from the global RNG,
    so upstream's episodes each get their own pose; the harness seeds it per episode."""
    from bench.sim.env import LiberoEnv
    from bench.sim.libero import load_init_states, suite_tasks

    task = suite_tasks("libero_spatial")[4]
    init = load_init_states(task.init_states_file)
    env = LiberoEnv(task.bddl_file, image_size=32)

    def fixtures(fixture_seed):
        env.reset(seed=7, options={"init_state": init[0], "fixture_seed": fixture_seed})
        return env.model.body_pos.copy()

    a = fixtures([7, 1, 4, 0])
    assert np.array_equal(a, fixtures([7, 1, 4, 0])) and not np.array_equal(a, fixtures([7, 1, 4, 1]))
    # a sample that finds no free spot is drawn again, as LIBERO's reset retries it: from the
    # same stream, so the episode still gets one pose (here the stream's third draw)
    from robosuite.utils.errors import RandomizationError

    sampler = env._env.env.placement_initializer
    real, calls = sampler.sample, []

    def flaky():
        calls.append(1)
        out = real()
        if len(calls) < 3:
            raise RandomizationError("no free spot")
        return out

    sampler.sample = flaky
    env._place_fixtures([7, 1, 4, 0])
    assert len(calls) == 3 and not np.array_equal(a, env.model.body_pos)

    def never():
        raise RandomizationError("no free spot")

    sampler.sample = never
    with pytest.raises(EpisodeError, match="no placement of the fixtures in 1000 samples"):
        env._place_fixtures([7, 1, 4, 0])
    sampler.sample = real
    assert np.array_equal(a, fixtures([7, 1, 4, 0]))
    env.close()


_FREED = r"""
import resource, sys, weakref
from bench.sim.render import setup_gl
setup_gl()
from bench.sim.env import LiberoEnv
from bench.sim.libero import load_init_states, suite_tasks
task = suite_tasks("libero_goal")[2]
init = load_init_states(task.init_states_file)
sims = []
for _ in range(3):
    env = LiberoEnv(task.bddl_file, image_size=32)
    env.reset(seed=0, options={"init_state": init[0]})
    env.step([0, 0, 0, 0, 0, 0, -1], render=True)
    env.images()
    sims.append(weakref.ref(env.sim))
    env.close()
    print("alive after close:", [s() is not None for s in sims], flush=True)
env = LiberoEnv(task.bddl_file, image_size=32)  # left open at exit
"""


def test_a_closed_scene_is_freed_at_once_and_an_open_one_closes_quietly_at_exit():
    """Each scene (model, data, GL context: ~700 MB on this renderer) must be freed when it is
    closed, before a next one is built beside it. The first one built in a process was kept for
    good (PyOpenGL keeps the traceback of its first import, whose frames held that scene), and
    later ones until some collection ran. A scene still open at exit closes before robosuite
    terminates the EGL display, without an error printed."""
    import os
    import subprocess
    import sys

    from tests.helpers import ROOT

    p = subprocess.run([sys.executable, "-c", _FREED], capture_output=True, text=True,
                       timeout=300, cwd=ROOT, env=dict(os.environ))
    assert p.returncode == 0, p.stderr
    assert p.stdout.splitlines() == ["alive after close: [False]",
                                     "alive after close: [False, False]",
                                     "alive after close: [False, False, False]"], p.stdout
    assert "Exception ignored" not in p.stderr and "EGLError" not in p.stderr, p.stderr
