"""The scripted privileged pick-and-place baseline: its state machine on synthetic observations,
then a real success on libero_spatial task 0 under the openpi protocol."""

import numpy as np
import pytest

from policies.scripted import ScriptedPolicy, container_of, pick_place_goal

DOWN = np.array([1.0, 0.0, 0.0, 0.0])  # xyzw: gripper pointing down (LIBERO's start)
OPEN_W, SHUT_W = 0.078, 0.02


def make_obs(eef, objects, goal, width=OPEN_W):
    return {
        "eef_pos": np.array(eef, dtype=float), "eef_quat": DOWN.copy(),
        "gripper_qpos": np.array([width / 2, -width / 2]), "joint_pos": np.zeros(7),
        "instruction": "put it there",
        "privileged": {"goal": goal, "eef_pos": np.array(eef, dtype=float),
                       "objects": {n: {"pos": np.array(p, dtype=float),
                                       "quat": np.array([1.0, 0, 0, 0])}
                                   for n, p in objects.items()}},
    }


GOAL_IN = [["in", "alphabet_soup_1", "basket_1_contain_region"]]


def test_goal_parsing():
    objs = {"basket_1": {}, "alphabet_soup_1": {}, "plate_1": {}}
    assert container_of("basket_1_contain_region", objs) == "basket_1"
    assert container_of("plate_1", objs) == "plate_1"
    assert pick_place_goal(GOAL_IN, objs) == ("in", "alphabet_soup_1", "basket_1")
    assert pick_place_goal([["open", "wooden_cabinet_1_middle_region"]], objs) is None
    # multi-goal: the first pick-and-place goal is taken
    two = [["open", "x_region"], ["on", "plate_1", "basket_1"],
           ["in", "alphabet_soup_1", "basket_1"]]
    assert pick_place_goal(two, objs) == ("on", "plate_1", "basket_1")


def test_phase_transitions_on_synthetic_observations():
    pol = ScriptedPolicy()
    pol.reset(None)
    soup, basket = [0.0, -0.2, 0.038], [0.0, 0.25, -0.005]
    gz = soup[2] + 0.012  # the soup's grasp height (GEOMETRY)
    objs = {"alphabet_soup_1": soup, "basket_1": basket}

    a = pol.act(make_obs([-0.15, 0.0, 0.25], objs, GOAL_IN))
    assert a.shape == (5, 7) and np.all(np.abs(a) <= 1)
    assert pol.phase == "approach" and pol.task == ("in", "alphabet_soup_1", "basket_1")
    assert a[0, 0] > 0 and a[0, 1] < 0 and np.all(a[:, 6] == -1)  # towards the soup, open
    assert np.allclose(a[:, 3:6], 0)  # orientation held

    pol.act(make_obs([0.0, -0.2, gz + pol.hover], objs, GOAL_IN))  # hovering above it
    assert pol.phase == "descend"
    a = pol.act(make_obs([0.0, -0.2, gz + 0.03], objs, GOAL_IN))
    assert pol.phase == "descend" and a[0, 2] < 0
    a = pol.act(make_obs([0.0, -0.2, gz + 0.002], objs, GOAL_IN))
    assert pol.phase == "grasp" and np.all(a[:, 6] == 1)  # at the grasp point: close

    eef = np.array([0.0, -0.2, gz])
    for w in (0.06, 0.04, 0.03, 0.03, 0.03):  # the fingers close, then stop on the can
        a = pol.act(make_obs(eef, objs, GOAL_IN, width=w))
    assert pol.phase == "lift" and a[0, 2] > 0 and np.all(a[:, 6] == 1)
    assert pol.carry_z > 0.146 + 0.038  # the can's bottom clears the basket's rim

    off = np.array(soup) - eef  # the can now moves with the gripper
    eef = np.array([0.0, -0.2, pol.carry_z])
    objs = {"alphabet_soup_1": eef + off, "basket_1": basket}
    a = pol.act(make_obs(eef, objs, GOAL_IN, width=0.03))
    assert pol.phase == "transport" and a[0, 1] > 0  # towards the basket

    eef = np.array([0.0, 0.25 - off[1], pol.carry_z])
    objs = {"alphabet_soup_1": eef + off, "basket_1": basket}
    pol.act(make_obs(eef, objs, GOAL_IN, width=0.03))
    assert pol.phase == "transport"  # over the basket, but still moving: waits a call
    a = pol.act(make_obs(eef, objs, GOAL_IN, width=0.03))
    assert pol.phase == "lower" and a[0, 2] < 0 and np.all(a[:, 6] == 1)

    o = make_obs(eef, objs, GOAL_IN, width=0.03)
    place_z = pol._place_height(o, o["privileged"]["objects"])
    eef = np.array([eef[0], eef[1], place_z])
    objs = {"alphabet_soup_1": eef + off, "basket_1": basket}
    a = pol.act(make_obs(eef, objs, GOAL_IN, width=0.03))
    assert pol.phase == "release" and np.all(a[:, 6] == -1)
    for _ in range(4):
        pol.act(make_obs(eef, objs, GOAL_IN, width=OPEN_W))
    assert pol.phase == "retreat"
    for _ in range(6):
        a = pol.act(make_obs(eef, objs, GOAL_IN, width=OPEN_W))
    assert pol.phase == "done" and np.all(a[:, 6] == -1)
    assert pol.history[:8] == ["approach", "descend", "grasp", "lift", "transport", "lower",
                               "release", "retreat"]

    pol.reset(None)  # reset clears the episode's state
    assert pol.phase == "approach" and pol.task is None and pol.history == []


def test_a_lost_object_is_regrasped():
    pol = ScriptedPolicy()
    soup, basket = [0.0, -0.2, 0.038], [0.0, 0.25, -0.005]
    objs = {"alphabet_soup_1": soup, "basket_1": basket}
    gz = soup[2] + 0.012
    pol.act(make_obs([0.0, -0.2, gz + pol.hover], objs, GOAL_IN))
    pol.act(make_obs([0.0, -0.2, gz + 0.002], objs, GOAL_IN))
    for w in (0.05, 0.03, 0.03, 0.03):
        pol.act(make_obs([0.0, -0.2, gz], objs, GOAL_IN, width=w))
    assert pol.phase == "lift"
    a = pol.act(make_obs([0.0, -0.2, gz + 0.06], objs, GOAL_IN, width=0.03))  # can stayed put
    assert pol.phase == "approach" and pol.retries == 1 and np.all(a[:, 6] == -1)


def test_bowl_rim_grasp_and_unhandled_goals():
    pol = ScriptedPolicy()
    objs = {"akita_black_bowl_1": [0.0, 0.0, 0.9], "plate_1": [0.0, 0.25, 0.9],
            "cookies_1": [0.0, 0.09, 0.91]}
    pol.act(make_obs([-0.2, 0.0, 1.17], objs, [["on", "akita_black_bowl_1", "plate_1"]]))
    g = pol._grasp_point(make_obs([0, 0, 0], objs, [])["privileged"]["objects"])
    # by the rim, on the side away from the cookie box (+y), fingers still at y-closing yaw
    assert np.isclose(np.linalg.norm(g[:2]), 0.047) and g[1] < 0
    assert len(pol.candidates) == 4

    idle = ScriptedPolicy()
    for _ in range(3):
        a = idle.act(make_obs([-0.2, 0, 1.17], objs, [["open", "wooden_cabinet_1_top_region"]]))
    assert idle.phase == "idle" and np.allclose(a[:, :6], 0) and np.all(a[:, 6] == -1)


def test_deterministic():
    objs = {"alphabet_soup_1": [0.1, -0.2, 0.038], "basket_1": [0.0, 0.25, -0.005]}
    outs = []
    for _ in range(2):
        pol = ScriptedPolicy()
        outs.append([pol.act(make_obs(e, objs, GOAL_IN)) for e in
                     ([-0.15, 0, 0.25], [0.0, -0.1, 0.2], [0.1, -0.2, 0.13])])
    assert all(np.array_equal(x, y) for x, y in zip(*outs))


@pytest.mark.sim
def test_succeeds_on_libero_spatial_task0(libero_env, spatial_task0):
    from bench.execution.episode import run_episode
    from bench.core.spec import EpisodeSpec
    from bench.core.vocab import PROTOCOLS
    from bench.sim.libero import load_init_states

    p = PROTOCOLS["openpi"]
    limit = p.limit("libero_spatial")
    spec = EpisodeSpec(suite="libero_spatial", task_suite="libero_spatial", task_id=0,
                       task_name=spatial_task0.name, bddl_file=spatial_task0.bddl_file,
                       init_states_file=spatial_task0.init_states_file, init_state=0,
                       instruction=spatial_task0.language, seed=42, policy="scripted",
                       policy_config={}, max_steps=limit, wait_steps=p.wait_steps,
                       replan_steps=p.replan_steps)
    init = load_init_states(spatial_task0.init_states_file)[0]
    pol = ScriptedPolicy()
    out = run_episode(libero_env, pol, spec, init)
    assert out["success"] == 1 and out["steps"] < limit, (out, pol.history)
    assert not ScriptedPolicy.needs_images
