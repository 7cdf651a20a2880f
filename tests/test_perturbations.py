"""The seven perturbations on the real simulator (libero_spatial task 0, 64x64 images).

What must hold: each transform changes what it names and nothing else (the visual ones leave the
physics bit-identical), same spec and seed give identical images and states and another seed
differs, the effect grows with the level, and nothing leaks into the next episode.
"""

import numpy as np
import pytest

from perturbations import DIMENSIONS, PERTURBATIONS

pytestmark = pytest.mark.sim

ACTIONS = np.random.default_rng(0).uniform(-0.6, 0.6, (5, 7))
ACTIONS[:, 6] = [-1, -1, 1, 1, 1]


@pytest.fixture(scope="module")
def env(spatial_task0):
    from bench.sim.env import LiberoEnv

    e = LiberoEnv(spatial_task0.bddl_file, image_size=64)
    yield e
    e.close()


@pytest.fixture(scope="module")
def init(spatial_task0):
    from bench.sim.libero import load_init_states

    return load_init_states(spatial_task0.init_states_file)[0]


def make(name, seed=1, **params):
    p = PERTURBATIONS.get(name)(**params)
    return [(p, p.sample(np.random.default_rng(seed)))]


def rollout(env, init, perts=(), seed=0, actions=ACTIONS):
    """(qpos trajectory, images at reset, images at the end, instruction)."""
    _, info = env.reset(seed=seed, options={"init_state": init, "perturbations": list(perts)})
    first = env.images()
    qs = [env.data.qpos.copy()]
    for i, a in enumerate(actions):
        env.step(a, render=i == len(actions) - 1)
        qs.append(env.data.qpos.copy())
    return np.array(qs), first, env.images(), info["instruction"]


@pytest.fixture(scope="module")
def clean(env, init):
    return rollout(env, init)


def diff(a, b) -> float:
    return float(np.abs(a.astype(np.int16) - b).mean())


VISUAL = [  # (name, params, agentview changes, wrist changes)
    ("camera", {"level": 4}, True, False),
    ("camera", {"view": "30/15/120/4/6"}, True, False),
    ("light", {"level": 4}, True, True),
    ("background", {"level": 5}, True, None),
    ("noise", {"kind": "fog", "level": 3}, True, False),
    ("noise", {"kind": "motion_blur", "level": 2, "wrist": True}, True, True),
    ("language", {"level": 3}, False, False),
    ("robot", {"appearance": "red"}, True, True),
]


@pytest.mark.parametrize("name,params,agent,wrist", VISUAL)
def test_visual_transforms_leave_physics_bit_identical(env, init, clean, name, params, agent,
                                                       wrist):
    perts = make(name, **params)
    assert perts[0][0].visual_only
    qs, first, last, text = rollout(env, init, perts)
    assert np.array_equal(qs, clean[0])  # joints and objects, every step
    assert (diff(first["agentview"], clean[1]["agentview"]) > 1) == agent
    if wrist is not None:
        assert (not np.array_equal(first["wrist"], clean[1]["wrist"])) == wrist
    assert (text != clean[3]) == (name == "language")


def test_camera_upstream_pose_lands_in_the_model(env, init):
    from perturbations.camera import qnorm, upstream_pose

    rollout(env, init, make("camera", view="90/0/100/0/0"), actions=())
    cid = env.model.cam("agentview").id
    p, q = upstream_pose([90, 0, 100, 0, 0], "tabletop")
    np.testing.assert_allclose(env.model.cam_pos[cid], p)
    np.testing.assert_allclose(env.model.cam_quat[cid], qnorm(q))


CASES = [(d, {}) for d in DIMENSIONS if d != "robot"] + [
    ("robot", {"mode": "start"}), ("robot", {"mode": "liberoplus"}),
    ("background", {"kind": "procedural"}), ("noise", {"kind": "gaussian_noise"})]


@pytest.mark.parametrize("name,params", CASES)
def test_determinism(env, init, name, params):
    short = ACTIONS[:2]
    a = rollout(env, init, make(name, seed=1, **params), actions=short)
    b = rollout(env, init, make(name, seed=1, **params), actions=short)
    assert np.array_equal(a[0], b[0]) and a[3] == b[3]
    for k in ("agentview", "wrist"):
        assert np.array_equal(a[1][k], b[1][k]) and np.array_equal(a[2][k], b[2][k])
    # another seed: another draw (for noise, the frame generator follows the episode seed)
    c = rollout(env, init, make(name, seed=2, **params), actions=short,
                seed=1 if name == "noise" else 0)
    changed = (not np.array_equal(a[0], c[0]) or a[3] != c[3]
               or not np.array_equal(a[2]["agentview"], c[2]["agentview"]))
    assert changed


def _effects(env, init, clean, name, params, measure):
    out = []
    for lv in range(1, 6):
        qs, first, _, _ = rollout(env, init, make(name, level=lv, **params), actions=())
        out.append(measure(qs[0], first))
    return out


PIXEL = [("camera", {}), ("light", {}), ("background", {}), ("background", {"kind": "tint"}),
         ("noise", {"kind": "fog"}), ("noise", {"kind": "motion_blur"}),
         ("noise", {"kind": "gaussian_blur"}), ("noise", {"kind": "zoom_blur"})]


@pytest.mark.parametrize("name,params", PIXEL)
def test_pixel_effect_grows_with_level(env, init, clean, name, params):
    eff = _effects(env, init, clean, name, params,
                   lambda q, im: diff(im["agentview"], clean[1]["agentview"]))
    assert all(a < b for a, b in zip(eff, eff[1:])), eff


def test_robot_pose_change_grows_with_level(env, init, clean):
    arm = slice(0, 7)
    eff = _effects(env, init, clean, "robot", {"mode": "start"},
                   lambda q, im: np.linalg.norm(q[arm] - clean[0][0][arm]))
    assert all(a < b for a, b in zip(eff, eff[1:])), eff
    # liberoplus mode: the arm starts at the stored pose; only the controller's nullspace target
    # is perturbed, so the arm drifts away from where the clean episode's arm goes
    noop = np.tile([0, 0, 0, 0, 0, 0, -1.0], (10, 1))
    ref, *_ = rollout(env, init, actions=noop)
    drift = []
    for lv in (1, 3, 5):
        perts = make("robot", level=lv)
        qs, *_ = rollout(env, init, perts, actions=noop)
        assert np.array_equal(qs[0][arm], clean[0][0][arm])
        ctrl = env.robosuite_env.robots[0].controller
        np.testing.assert_allclose(ctrl.initial_joint, perts[0][1]["qpos"], atol=1e-9)
        drift.append(np.linalg.norm(qs[-1][arm] - ref[-1][arm]))
    assert 0 < drift[0] < drift[1] < drift[2], drift


def test_robot_start_mode_is_collision_free(env, init):
    from perturbations.robot import penetrates

    for seed in (1, 2, 3):
        perts = make("robot", seed=seed, level=5, mode="start")
        rollout(env, init, perts, actions=())
        assert not penetrates(env)
        ctrl = env.robosuite_env.robots[0].controller
        np.testing.assert_allclose(ctrl.initial_joint, env.data.qpos[:7], atol=1e-9)


def test_layout_displacement_grows_with_level_settled_collision_free(env, init, clean):
    from perturbations.layout import _penetrations, movable_objects

    objs = movable_objects(env.model)
    adr = np.array([a for _, a, _ in objs])[:, None] + np.arange(2)
    bodies = {int(env.model.body_rootid[b]) for _, _, b in objs}
    eff = []
    for lv in range(1, 6):
        qs, *_ = rollout(env, init, make("layout", level=lv), actions=())
        eff.append(np.linalg.norm(qs[0][adr] - clean[0][0][adr], axis=1).mean())
        assert _penetrations(env.model, env.data, bodies) == 0
        assert np.abs(env.data.qvel[9:]).max() < 0.05  # at rest before the first observation
    assert all(a < b for a, b in zip(eff, eff[1:])), eff
    assert 0.04 < eff[-1] < 0.10  # level 5: mean 7.1 cm before settling


def test_no_leak_between_episodes(env, init, clean):
    everything = []
    for name, params in [("camera", {"level": 5, "fovy": 60}), ("robot", {"level": 5,
                         "mode": "start", "appearance": True}), ("language", {"level": 5}),
                         ("light", {"level": 5}), ("background", {"level": 5}),
                         ("noise", {"kind": "glass_blur", "level": 5, "wrist": True}),
                         ("layout", {"level": 5})]:
        everything += make(name, **params)
    rollout(env, init, actions=())
    fields = {f: getattr(env.model, f).copy() for f in env._pristine}
    tex = env.model.tex_data.copy()
    perturbed = rollout(env, init, everything)
    assert not np.array_equal(perturbed[0], clean[0])
    after = rollout(env, init)
    assert np.array_equal(after[0], clean[0]) and after[3] == clean[3]
    for k in ("agentview", "wrist"):
        assert np.array_equal(after[1][k], clean[1][k]) and np.array_equal(after[2][k], clean[2][k])
    for f, v in fields.items():
        assert np.array_equal(getattr(env.model, f), v), f
    assert np.array_equal(env.model.tex_data, tex)
    robot = env.robosuite_env.robots[0]
    np.testing.assert_array_equal(robot.init_qpos, robot.robot_model.init_qpos)


def test_noise_draws_follow_the_frame_seed(env, init):
    """The image-noise stream is seeded per scene (the episode passes one derived from its
    scene_key), so two variants that share a run seed do not share one corruption."""
    perts = make("noise", kind="glass_blur", level=3)

    def frame(frame_seed):
        env.reset(seed=42, options={"init_state": init, "perturbations": list(perts),
                                    "frame_seed": frame_seed})
        return env.images()["agentview"]

    a, b = frame([1, 2]), frame([1, 3])
    assert np.array_equal(a, frame([1, 2])) and not np.array_equal(a, b)


def test_an_episode_seeds_its_noise_from_its_scene(env, init, spatial_task0):
    """Two official-style noise variants that share the run seed get other draws; one variant
    run twice gets the same (the episode derives the frame seed from its scene_key)."""
    from bench.execution.episode import episode_steps
    from bench.core.spec import EpisodeSpec
    from policies.base import Policy  # reads images (needs_images); the loop only resets it

    t = spatial_task0
    perts = make("noise", kind="glass_blur", level=3)

    def first_frame(variant_id):
        spec = EpisodeSpec(
            suite="libero_plus", task_suite="libero_spatial", task_id=0, task_name=t.name,
            bddl_file=t.bddl_file, init_states_file=t.init_states_file, init_state=0,
            instruction=t.language, seed=42, policy="noop", policy_config={}, max_steps=2,
            wait_steps=0, replan_steps=1, image_size=64, dimension="noise",
            variant={"id": variant_id})
        obs = next(episode_steps(env, Policy(), spec, init, perts))
        return obs["agentview_image"]

    a = first_frame(1)
    assert np.array_equal(a, first_frame(1)) and not np.array_equal(a, first_frame(2))


def test_a_frames_noise_does_not_depend_on_who_read_frames_before(env, init):
    """With --video the recorder reads every step's frame, the policy only at queries: the
    policy's frame must be the same either way (the noise generator is the step's own)."""
    perts = make("noise", kind="glass_blur", level=3)
    a = np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])

    def frame_at_step_3(read_every_step):
        env.reset(seed=42, options={"init_state": init, "perturbations": list(perts),
                                    "frame_seed": [5, 6]})
        for i in range(3):
            env.step(a, render=read_every_step or i == 2)
            if read_every_step:
                env.images()
        first = env.images()["agentview"]
        assert np.array_equal(first, env.images()["agentview"])  # the same between two steps
        return first

    assert np.array_equal(frame_at_step_3(True), frame_at_step_3(False))
