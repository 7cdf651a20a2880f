"""Goal progress and the end reason in every row, on real scenes: each BDDL goal predicate is
evaluated on its own at every step; ``goal_final`` (the fraction holding at the end),
``goal_best`` (the most in any state the policy saw) and ``goal_held`` (which) agree with the
trace and with LIBERO's own success check."""

import numpy as np
import pytest

from bench.sim import traces
from tests.helpers import rows, run_bench

pytestmark = pytest.mark.sim


def run(out, policy, suite, task, *extra):
    p = run_bench("run", "--policy", policy, "--suite", suite, "--tasks", str(task),
                  "--episodes-per-task", "1", "--out", str(out), "--quiet", *extra)
    assert p.returncode == 0, p.stderr
    (r,) = rows(out)
    assert r["status"] == "ok", r["error"]
    return r, traces.load(out, r["episode_key"])


def test_a_scripted_success_holds_the_whole_goal(tmp_path):
    r, t = run(tmp_path / "r", "scripted", "libero_spatial", 0)
    assert r["success"] == "1" and r["end_reason"] == "success"
    assert (r["goal_final"], r["goal_best"]) == ("1.0", "1.0")
    assert r["goal_held"] == "On(akita_black_bowl_1,plate_1)"
    # the goal held first at the last step, which LIBERO's check called done
    assert t.done[-1] and not t.done[:-1].any()
    assert t.goal[-1].all() and not t.goal[:-1].any()
    assert t.steps == int(r["steps"])


def test_noop_keeps_its_scenes_base_value(tmp_path):
    """libero_10 task 8 (both moka pots on the stove, the stove on): the stove starts on, so
    the scene's base value is 1/3, and holding still keeps it."""
    r, t = run(tmp_path / "r", "noop", "libero_10", 8, "--max-steps", "12")
    assert r["success"] == "0" and r["end_reason"] == "max_steps"
    assert float(r["goal_final"]) == float(r["goal_best"]) == pytest.approx(1 / 3, abs=1e-6)
    assert r["goal_held"] == "Turnon(flat_stove_1)"
    assert t.goal_names == ["On(moka_pot_1,flat_stove_1_cook_region)",
                            "On(moka_pot_2,flat_stove_1_cook_region)", "Turnon(flat_stove_1)"]
    assert (t.goal == [False, False, True]).all()  # in every state, from the reset on


def test_placing_one_of_two_objects_is_half_the_goal(tmp_path):
    """libero_10 task 0 (the soup and the sauce in the basket; noop's base value 0): scripted
    attempts only the first pick-and-place goal, so it ends with half of the goal held."""
    r, t = run(tmp_path / "r", "scripted", "libero_10", 0, "--max-steps", "170")
    assert r["success"] == "0" and r["end_reason"] == "max_steps"
    assert (r["goal_final"], r["goal_best"]) == ("0.5", "0.5")
    assert r["goal_held"] == "In(alphabet_soup_1,basket_1_contain_region)"
    f = t.goal_fraction
    assert f[0] == 0 and f[-1] == 0.5 and set(np.unique(f)) == {0.0, 0.5}
    first = int(np.argmax(f > 0))
    assert first > t.wait_steps + 20 and (f[first:] == 0.5).all()  # placed, and it stayed
    assert not t.goal[:, 1].any()


def test_grasping_without_placing_holds_none_of_it(tmp_path):
    """The bowl lifted and held in the air: nothing of its goal holds (the base value), and the
    gripper stays closed on it to the end."""
    r, t = run(tmp_path / "r", "tests.standins.traces:GraspThenHoldPolicy", "libero_spatial",
               0, "--max-steps", "120", "--protocol", "openpi")
    assert r["end_reason"] == "max_steps" and r["success"] == "0"
    assert (r["goal_final"], r["goal_best"], r["goal_held"]) == ("0.0", "0.0", "")
    width = t.gripper_qpos[:, 0] - t.gripper_qpos[:, 1]
    assert width[t.wait_steps] > 0.04 and 0.003 < width[-1] < 0.02  # closed on the bowl's rim
    z = t.eef_pos[:, 2]
    assert z[-1] > z.min() + 0.05  # lifted from where it grasped
    assert (t.action[-20:, 6] == 1).all()  # and holding
