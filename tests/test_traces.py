"""Per-step traces (traces/<episode_key>.npz): written for every episode of a real run by
default, read back with bench.sim.traces.load, consistent with the rows; a side output that
never fails its episode, is never duplicated and leaves nothing unfinished."""

import numpy as np
import pytest

from bench.core.errors import BenchError
from bench.core.vocab import NOOP_ACTION
from bench.sim import traces
from tests.helpers import FAST, rows, run_bench

pytestmark = pytest.mark.sim

TASK = ["--suite", "libero_goal", "--tasks", "2"]


def run(out, policy="random", n=2, *extra):
    return run_bench("run", "--policy", policy, *TASK, "--episodes-per-task", str(n),
                     "--out", str(out), *FAST, *extra)


def test_every_episode_has_a_trace_that_matches_its_row(tmp_path):
    out = tmp_path / "r"
    p = run(out)
    assert p.returncode == 0, p.stderr
    rs = rows(out)
    assert len(rs) == 2 and not any(r["flags"] for r in rs)
    assert sorted(f.name for f in (out / "traces").iterdir()) == sorted(
        [".partial", *(f"{r['episode_key']}.npz" for r in rs)])
    assert not list((out / "traces" / ".partial").iterdir())
    for r in rs:
        t = traces.load(out, r["episode_key"])
        assert t.episode_key == r["episode_key"] and t.attempt == 1
        # FAST: 2 wait steps, then 6 policy steps; random returns chunks of 5, replan 5
        assert (t.wait_steps, t.steps, t.replan_steps) == (2, int(r["steps"]), 5) == (2, 6, 5)
        assert t.action.shape == (8, 7) and t.action.dtype == np.float64
        for name, width in (("eef_pos", 3), ("eef_quat", 4), ("gripper_qpos", 2),
                            ("joint_pos", 7)):
            a = getattr(t, name)
            assert a.shape == (9, width) and a.dtype == np.float32 and np.isfinite(a).all()
        assert np.allclose(np.linalg.norm(t.eef_quat, axis=1), 1, atol=1e-4)
        assert t.goal_names == ["On(wine_bottle_1,wooden_cabinet_1_top_side)"]
        assert t.goal.shape == (9, 1)
        assert t.done.shape == (8,) and not t.done.any() and not t.success
        assert t.end_reason == r["end_reason"] == "max_steps"
        # the queries: after the wait steps, and after the first chunk's 5 rows
        assert list(t.query_step) == [2, 7] and list(t.chunk_offsets) == [0, 5, 10]
        assert t.chunk_actions.shape == (10, 7) and t.chunk_actions.dtype == np.float32
        assert np.isfinite(t.latency_s).all() and (t.latency_s >= 0).all()
        assert t.latency_s.sum() <= float(r["policy_s"]) + 1e-3
        # what ran: the no-op while settling, then each chunk's first rows
        assert (t.action[:2] == np.asarray(NOOP_ACTION)).all()
        assert np.array_equal(t.action[2:7].astype(np.float32), t.chunk(0))
        assert np.array_equal(t.action[7:8].astype(np.float32), t.chunk(1)[:1])
        # the arm moved under random actions, and the trace saw it
        assert np.abs(t.joint_pos[-1] - t.joint_pos[2]).max() > 1e-3
        # the row's goal columns are the trace's last state
        assert float(r["goal_final"]) == t.goal_fraction[-1]
        assert float(r["goal_best"]) == t.goal_fraction[t.wait_steps:].max()
    # the two episodes differ (their seeds' random actions)
    a, b = (traces.load(out, r["episode_key"]) for r in rs)
    assert not np.array_equal(a.action, b.action)


def test_no_traces_writes_none(tmp_path):
    out = tmp_path / "r"
    p = run(out, "noop", 1, "--no-traces")
    assert p.returncode == 0, p.stderr
    assert not (out / "traces").exists()
    r = rows(out)[0]
    assert r["end_reason"] == "max_steps" and r["goal_final"] == "0.0"  # the columns stay
    with pytest.raises(BenchError, match=f"no trace of episode {r['episode_key']}"):
        traces.load(out, r["episode_key"])
    with pytest.raises(BenchError, match="is not an episode key"):
        traces.load(out, "../manifest")


def test_a_trace_that_cannot_be_saved_flags_its_row_and_the_episode_stands(tmp_path):
    """Init state 0's trace cannot take its name (a folder is there): its row is ok, flagged
    trace_lost with a warning; init state 1's trace is saved; nothing is left in .partial."""
    out = tmp_path / "r"
    p = run(out, "tests.standins.traces:BlockSideOutputsPolicy", 2,
            "--policy-arg", f"run_dir={out}")
    assert p.returncode == 0, p.stderr
    rs = {r["init_state"]: r for r in rows(out)}
    assert rs["0"]["status"] == "ok" and rs["0"]["flags"] == "trace_lost"
    assert rs["0"]["steps"] == "6" and rs["0"]["end_reason"] == "max_steps"
    assert f"warning: trace of {rs['0']['episode_key']} not saved: IsADirectoryError" \
        in p.stderr, p.stderr
    assert rs["1"]["flags"] == "" and traces.load(out, rs["1"]["episode_key"]).steps == 6
    assert not list((out / "traces" / ".partial").iterdir())


def test_a_retried_episode_has_one_trace_its_last_attempts(tmp_path):
    """Init state 0's worker is killed mid-episode; its retry writes the key's one trace."""
    out = tmp_path / "r"
    p = run(out, "tests.faulty:CrashOncePolicy", 2, "--policy-arg", f"marker_dir={tmp_path}")
    assert p.returncode == 0, p.stderr
    rs = {r["init_state"]: r for r in rows(out)}
    assert rs["0"]["attempt"] == "2"
    names = sorted(f.name for f in (out / "traces").glob("*.npz"))
    assert names == sorted(f"{r['episode_key']}.npz" for r in rs.values())
    assert traces.load(out, rs["0"]["episode_key"]).attempt == 2
    assert not list((out / "traces" / ".partial").iterdir())


def test_an_episode_that_errors_for_good_has_no_trace_and_leftovers_are_swept(tmp_path):
    out = tmp_path / "r"
    p = run(out, "tests.faulty:CrashOncePolicy", 2, "--retries", "0",
            "--policy-arg", f"marker_dir={tmp_path}")
    assert p.returncode == 1, p.stderr
    rs = {r["init_state"]: r for r in rows(out)}
    assert rs["0"]["status"] == "error" and rs["0"]["end_reason"] == "error"
    assert rs["0"]["goal_final"] == "" and rs["1"]["end_reason"] == "max_steps"
    assert [f.name for f in (out / "traces").glob("*.npz")] == [
        f"{rs['1']['episode_key']}.npz"]
    # as if a start had been killed outright mid-write: a resume with nothing left to run
    # removes what it left of this plan's episodes, and nothing else
    part = out / "traces" / ".partial"
    (part / f"{rs['0']['episode_key']}.npz").write_bytes(b"half")
    (part / "0123456789abcdef.npz").write_bytes(b"not this plan's")
    (out / "recordings" / ".partial").mkdir(parents=True)
    (out / "recordings" / ".partial" / f"{rs['0']['episode_key']}.rrd").write_bytes(b"half")
    p = run(out, "tests.faulty:CrashOncePolicy", 2, "--retries", "0",
            "--policy-arg", f"marker_dir={tmp_path}")
    assert p.returncode == 0 and "2 already finished" in p.stderr, p.stderr
    assert [f.name for f in part.iterdir()] == ["0123456789abcdef.npz"]
    assert not list((out / "recordings" / ".partial").iterdir())


def test_episode_log_never_raises_and_says_what_it_lost(tmp_path):
    """The log of an episode fed something it cannot hold is lost, not raised; an unwritable
    folder is a lost trace, said why."""
    from bench.core.spec import EpisodeSpec

    spec = EpisodeSpec(suite="libero_goal", task_suite="libero_goal", task_id=2, task_name="t",
                       bddl_file="x.bddl", init_states_file="x", init_state=0,
                       instruction="do it", seed=1, policy="noop", policy_config={},
                       max_steps=3, wait_steps=0, replan_steps=5)
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    log = traces.EpisodeLog(spec, blocked / "traces")
    log.start({}, ["On(a,b)"], np.array([False]))
    log.query(0, np.zeros((5, 7)))
    log.step(np.zeros(7), {}, False, np.array([True]))
    lost = log.close({"success": 0, "end_reason": "max_steps"})
    assert list(lost) == ["trace_lost"] and "NotADirectoryError" in lost["trace_lost"]
    log = traces.EpisodeLog(spec, tmp_path / "traces")
    log.start({}, ["On(a,b)"], np.array([False]))
    log.step(np.zeros(6), {}, False, np.array([True]))  # not a 7-action: lost, not raised
    assert "ValueError" in log.close({"success": 0})["trace_lost"]
    assert not (tmp_path / "traces" / f"{spec.episode_key}.npz").exists()
