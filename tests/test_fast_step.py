"""The fast step is robosuite's step, bit for bit; frames rendered on demand are the standard
loop's observation frames, pixel for pixel."""

import collections

import numpy as np
import pytest

pytestmark = pytest.mark.sim

# everything the next substep or an observation can read
FIELDS = ("qpos", "qvel", "qacc", "qacc_warmstart", "act", "ctrl", "qfrc_applied", "xpos", "xquat",
          "site_xpos", "cvel", "efc_force", "qfrc_constraint", "actuator_force", "sensordata")


def actions(n, seed):
    """Random arm motion, gripper closing halfway through (so fingers touch things)."""
    a = np.random.default_rng(seed).uniform(-1, 1, (n, 7))
    a[:, 6] = np.where(np.arange(n) < n // 2, -1.0, 1.0)
    return a


def assert_same_step(a, b, ra, rb, where):
    for f in FIELDS:
        x, y = getattr(a.data, f), getattr(b.data, f)
        assert np.array_equal(x, y), f"{where}: {f} differs by {np.abs(x - y).max()}"
    assert ra[0].keys() == rb[0].keys()
    for k in ra[0]:
        assert np.array_equal(ra[0][k], rb[0][k]), f"{where}: observation {k} differs"
    assert ra[1:3] == rb[1:3], where
    ca, cb = a.robosuite_env.robots[0], b.robosuite_env.robots[0]
    assert np.array_equal(ca.torques, cb.torques) and np.array_equal(
        ca.gripper.current_action, cb.gripper.current_action), where


@pytest.mark.parametrize("suite,task", [("libero_spatial", 0), ("libero_goal", 1)])
def test_fast_step_is_bit_identical_to_robosuite(suite, task):
    """Two episodes (soft reset in between), stock robosuite step vs FastStepper, both fast and
    with robosuite's own control code (fast=False); whole mjData compared after every step."""
    from bench.sim.env import LiberoEnv
    from bench.sim.fast_step import FastStepper
    from bench.sim.libero import load_init_states, suite_tasks

    t = suite_tasks(suite)[task]
    init = load_init_states(t.init_states_file)
    stock, fast = LiberoEnv(t.bddl_file, image_size=32), LiberoEnv(t.bddl_file, image_size=32)
    try:
        assert fast._stepper.reason is None  # LIBERO's Panda + OSC_POSE takes the fast path
        slow = FastStepper(fast.robosuite_env, fast=False)
        for ep, stepper in enumerate([fast._stepper, fast._stepper, slow]):
            opts = {"init_state": init[ep]}
            stock.reset(seed=ep, options=opts)
            fast.reset(seed=ep, options=opts)
            for i, act in enumerate(actions(30, ep)):
                ra = stock.robosuite_env.step(act)
                rb = stepper.step(act)
                assert_same_step(stock, fast, ra, rb, f"{stepper.reason} ep{ep} step{i}")
    finally:
        stock.close()
        fast.close()


def test_on_demand_frames_are_the_standard_loops_frames(libero_env, spatial_task0):
    """The standard loop's images come from robosuite's camera observables, which sample after
    the 23rd of a control step's 25 substeps; the harness renders exactly there."""
    from bench.sim.env import LiberoEnv
    from bench.sim.libero import load_init_states

    init = load_init_states(spatial_task0.init_states_file)
    std = LiberoEnv(spatial_task0.bddl_file, image_size=64, render_every_step=True)
    try:
        opts = {"init_state": init[1]}
        std.reset(seed=3, options=opts)
        libero_env.reset(seed=3, options=opts)
        for k in ("agentview", "wrist"):  # after reset: the forced observation update's frames
            assert np.array_equal(std.images()[k], libero_env.images()[k])
        moved = 0
        for i, act in enumerate(actions(12, 5)):
            std.step(act)
            render = i % 3 == 2
            libero_env.step(act, render=render)
            if render:
                a, b = std.images(), libero_env.images()
                for k in ("agentview", "wrist"):
                    assert np.array_equal(a[k], b[k]), (i, k)
                end = libero_env.sim.render(camera_name="agentview", width=64, height=64)
                moved += not np.array_equal(end[::-1, ::-1], b["agentview"])
            else:
                with pytest.raises(RuntimeError, match="render=True"):
                    libero_env.images()
        # the end-of-step state differs from the sampled one: rendering it would be wrong
        assert moved >= 1
    finally:
        std.close()


def test_unsupported_controller_falls_back_with_a_reason(libero_env):
    from bench.sim.fast_step import unsupported_reason

    c = libero_env.robosuite_env.robots[0].controller
    assert unsupported_reason(libero_env.robosuite_env) is None
    c.interpolator_pos = object()
    try:
        assert "interpolator" in unsupported_reason(libero_env.robosuite_env)
    finally:
        c.interpolator_pos = None


def test_a_scene_class_that_overrides_step_is_refused(libero_env):
    """The fast step replays BDDLBaseDomain.step; a subclass that changes it must not be bypassed."""
    from bench.sim.fast_step import FastStepper

    env = libero_env.robosuite_env
    cls = type(env)
    odd = type("OddStep", (cls,), {"step": lambda self, action: cls.step(self, action)})
    env.__class__ = odd
    try:
        with pytest.raises(NotImplementedError, match="OddStep overrides step"):
            FastStepper(env)
    finally:
        env.__class__ = cls
    assert FastStepper(env).reason is None


def test_contact_check_answers_as_robosuite(libero_env, spatial_task0):
    """ContactCheck gives robosuite's answer at every success check of a scripted episode that
    succeeds (so the predicates see contacts begin), and for every pair of the scene's objects,
    fixtures and the gripper, with and without a second group, at every tenth check."""
    from robosuite.environments.base import MujocoEnv

    from bench.execution.episode import run_episode
    from bench.sim.fast_step import ContactCheck
    from bench.core.spec import EpisodeSpec
    from bench.core.vocab import PROTOCOLS
    from bench.sim.libero import load_init_states
    from policies.scripted import ScriptedPolicy

    e = libero_env.robosuite_env
    fast = e.__dict__["check_contact"]
    assert isinstance(fast, ContactCheck)
    groups = [*e.objects_dict.values(), *e.fixtures_dict.values(), e.robots[0].gripper,
              e.robots[0].gripper.contact_geoms[0]]
    answers, pairs = [], collections.Counter()

    def both(g1, g2=None):
        x = fast(g1, g2)
        assert x == MujocoEnv.check_contact(e, g1, g2)
        answers.append(x)
        if len(answers) % 10 == 0:
            for a in groups:
                for b in [*groups, None]:
                    y = fast(a, b)
                    assert y == MujocoEnv.check_contact(e, a, b), (a, b)
                    pairs[y] += 1
        return x

    p = PROTOCOLS["openpi"]
    spec = EpisodeSpec(suite="libero_spatial", task_suite="libero_spatial", task_id=0,
                       task_name=spatial_task0.name, bddl_file=spatial_task0.bddl_file,
                       init_states_file=spatial_task0.init_states_file, init_state=0,
                       instruction=spatial_task0.language, seed=42, policy="scripted",
                       policy_config={}, max_steps=p.limit("libero_spatial"),
                       wait_steps=p.wait_steps, replan_steps=p.replan_steps)
    e.check_contact = both
    try:
        out = run_episode(libero_env, ScriptedPolicy(), spec,
                          load_init_states(spatial_task0.init_states_file)[0])
    finally:
        e.check_contact = fast
    assert out["success"] == 1
    assert True in answers and False in answers
    assert pairs[True] > 0 and pairs[False] > 0
