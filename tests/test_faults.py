"""Fault injection with real processes: every planned key ends up exactly once, with the right
status and reason; infra failures never count as successes or failures."""

import csv
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.helpers import (FAST, ROOT, assert_all_ok_with_init0_retried, bench_cmd, rows,
                           run_bench, wait_for_rows)

pytestmark = pytest.mark.sim


def attempts(run_dir):
    p = run_dir / "attempts.csv"
    with open(p, newline="") as f:
        return list(csv.DictReader(f))


def base(out, policy, n=2, *extra):
    return ["run", "--policy", policy, "--suite", "libero_goal", "--tasks", "2",
            "--episodes-per-task", str(n), "--out", str(out), *FAST, *extra]


@pytest.mark.parametrize("policy, reason", [
    ("tests.faulty:RaisingPolicy", "policy: RuntimeError: injected policy failure"),
    ("tests.faulty:WrongShapePolicy", "policy: action chunk must have shape [k, 7], got [4, 6]"),
    # a malformed chunk is the policy's error row, not a dead worker
    ("tests.faulty:DictChunkPolicy", "policy: action chunk must be a [k, 7] array of numbers, "
                                     "got dict (TypeError: "),
])
def test_policy_faults_are_errors_retried_then_final(tmp_path, policy, reason):
    out = tmp_path / "r"
    p = run_bench(*base(out, policy, 2, "--retries", "1"))
    assert p.returncode == 1 and "2 errored for good" in p.stderr
    rs = rows(out)
    assert len(rs) == 2 and len({r["episode_key"] for r in rs}) == 2
    assert all(r["status"] == "error" and r["error"].startswith(reason) and r["success"] == ""
               and r["attempt"] == "2" for r in rs)
    assert len(attempts(out)) == 2  # the first attempts, kept for the record
    rep = run_bench("report", str(out), check=True).stdout
    assert "policy | 2 |" in rep  # errors by reason, excluded from rates


def test_nan_actions_are_the_policys_failure_not_an_error(tmp_path):
    """Upstream's loop counts an episode it cannot finish as failed; excluding it would raise a
    policy's success rate for emitting NaN."""
    out = tmp_path / "r"
    p = run_bench(*base(out, "tests.faulty:NaNPolicy", 2, "--retries", "1"))
    assert p.returncode == 0 and "0 errored for good" in p.stderr, p.stderr
    rs = rows(out)
    assert len(rs) == 2 and all(
        r["status"] == "ok" and r["success"] == "0" and r["steps"] == "0" and r["attempt"] == "1"
        and r["error"] == "invalid_action: action chunk contains NaN or inf"
        and "invalid_action" in r["flags"] for r in rs)
    assert not attempts(out)  # nothing to retry
    rep = run_bench("report", str(out), check=True).stdout
    pol = "tests.faulty:NaNPolicy"
    assert f"| {pol} | - | - | 0.00\u00a7 | - | 0.00*\u00a7 |" in rep and "Errors" not in rep
    assert "counted as failures" in rep and f"| {pol} | invalid_action | 2 |" in rep


def test_worker_killed_mid_episode_is_replaced_and_retried(tmp_path):
    out = tmp_path / "r"
    p = run_bench(*base(out, "tests.faulty:CrashOncePolicy", 3, "--policy-arg",
                        f"marker_dir={tmp_path}"))
    assert p.returncode == 0, p.stderr
    rs = rows(out)
    assert sorted(int(r["init_state"]) for r in rs) == [0, 1, 2]
    assert all(r["status"] == "ok" for r in rs)
    crashed = [r for r in rs if r["init_state"] == "0"][0]
    assert crashed["attempt"] == "2"
    att = attempts(out)
    assert len(att) == 1 and att[0]["error"].startswith("worker: process died (exit code -9)")


def test_a_killed_episodes_partial_video_does_not_outlive_the_run(tmp_path):
    """Init state 0's worker dies mid-episode, its recording half-written; with no retry left
    the episode errors for good, and the run must not leave that recording behind (a retry
    would record over it; nothing else would)."""
    out = tmp_path / "r"
    p = run_bench(*base(out, "tests.faulty:CrashOncePolicy", 2, "--retries", "0", "--video",
                        "--policy-arg", f"marker_dir={tmp_path}"))
    assert p.returncode == 1 and "1 errored for good" in p.stderr, p.stderr
    rs = {r["init_state"]: r for r in rows(out)}
    assert rs["0"]["status"] == "error" and rs["1"]["status"] == "ok"
    vids = sorted(v.name for v in (out / "videos").glob("*.mp4"))
    assert len(vids) == 1 and "_init01_" in vids[0], vids
    assert not list((out / "videos" / ".partial").iterdir())
    # as if a start had been killed outright (no clean-up) mid-way through init state 0: a
    # resume with nothing left to run removes what it left
    stem = vids[0].replace("_init01_", "_init00_").rsplit("_", 2)[0]
    stem += "_" + next(r["episode_key"][:8] for r in rows(out) if r["init_state"] == "0")
    (out / "videos" / ".partial" / f"{stem}.mp4").write_bytes(b"half")
    p = run_bench(*base(out, "tests.faulty:CrashOncePolicy", 2, "--retries", "0", "--video",
                        "--policy-arg", f"marker_dir={tmp_path}"))
    assert p.returncode == 0 and "2 already finished" in p.stderr, p.stderr
    assert not list((out / "videos" / ".partial").iterdir())


def test_an_episode_that_kills_its_batch_is_retried_alone(tmp_path):
    """With --envs-per-worker 2, init state 0 kills the worker whenever it is batched with
    another episode: both episodes lose their first attempt, and each is retried alone, so
    the healthy one is not lost with it on every attempt."""
    out = tmp_path / "r"
    p = run_bench(*base(out, "tests.faulty:BatchFaultsPolicy", 2, "--envs-per-worker", "2",
                        "--retries", "1", "--policy-arg", f"marker_dir={tmp_path}",
                        "--policy-arg", "mode=crash_in_batch"))
    assert p.returncode == 0, p.stderr
    rs = rows(out)
    assert sorted((r["init_state"], r["status"], r["attempt"]) for r in rs) == [
        ("0", "ok", "2"), ("1", "ok", "2")]
    att = attempts(out)
    assert len(att) == 2 and all(a["error"].startswith("worker: process died") for a in att)


def test_an_episode_that_ended_in_a_batch_keeps_its_row_when_the_worker_dies(tmp_path):
    """Init state 1 ends at its first query (a NaN chunk, a counted failure); the worker then
    dies while init state 0 goes on alone: only init state 0 is lost and retried."""
    out = tmp_path / "r"
    p = run_bench(*base(out, "tests.faulty:BatchFaultsPolicy", 2, "--envs-per-worker", "2",
                        "--policy-arg", f"marker_dir={tmp_path}",
                        "--policy-arg", "mode=nan_then_crash"))
    assert p.returncode == 0, p.stderr
    rs = {r["init_state"]: r for r in rows(out)}
    assert rs["1"]["attempt"] == "1" and rs["1"]["error"].startswith("invalid_action")
    assert rs["0"]["attempt"] == "2" and rs["0"]["status"] == "ok"
    att = attempts(out)
    assert [a["init_state"] for a in att] == ["0"]


def test_a_replacement_that_cannot_start_leaves_the_sweep_to_the_others(tmp_path):
    """The worker started in place of a crashed one cannot load the policy (a GPU still full, a
    mount gone): the sweep goes on with the other worker, not stopped. With none left it stops
    with one line and keeps every row so far."""
    out = tmp_path / "two"
    (tmp_path / "m2").mkdir()
    p = run_bench(*base(out, "tests.faulty:CrashThenUnloadablePolicy", 4, "--policy-arg",
                        f"marker_dir={tmp_path / 'm2'}", "--workers", "2"), timeout=300)
    assert p.returncode == 0, p.stderr
    assert ("warning: gave up replacing a worker: could not start the policy: RuntimeError: "
            "injected: the policy cannot be loaded any more; going on with 1 workers") in p.stderr
    assert_all_ok_with_init0_retried(out, 4)

    out = tmp_path / "one"
    (tmp_path / "m1").mkdir()
    p = run_bench(*base(out, "tests.faulty:CrashThenUnloadablePolicy", 2, "--policy-arg",
                        f"marker_dir={tmp_path / 'm1'}"), timeout=300)
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert len(err) == 1 and "every worker was lost and none could be replaced" in err[0], err
    assert "2 episodes were not run" in err[0] and "rerun the same command" in err[0]
    att = attempts(out)
    assert len(att) == 1 and att[0]["error"].startswith("worker: process died (exit code -9)")
    assert (out / "manifest.json").is_file() and not rows(out)


def test_a_policy_that_cannot_load_in_its_worker_is_one_line(tmp_path):
    """Its values pass the checks before the run; the worker's load fails (a corrupt
    checkpoint, say). The run dir it made is removed, and the error is all that is printed:
    not "run dir:", not "removed"."""
    out = tmp_path / "r"
    p = run_bench(*base(out, "tests.faulty:UnloadablePolicy", 1), timeout=120)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [
        "error: Bad config for policy 'tests.faulty:UnloadablePolicy': injected: the checkpoint "
        "cannot be loaded"], p.stderr
    assert not out.exists()
    # once a worker has loaded the policy, or when nothing is left to run, the dir is named
    for _ in range(2):
        p = run_bench(*base(out, "random", 1), check=True)
        assert p.stderr.splitlines().count(f"run dir: {out}") == 1, p.stderr


def test_a_worker_that_never_finishes_loading_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setenv("BENCH_START_TIMEOUT_S", "5")
    out = tmp_path / "r"
    t0 = time.monotonic()
    p = run_bench(*base(out, "tests.faulty:SlowToLoadPolicy", 1), timeout=120)
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert err == ["error: worker 0 did not start within 5 s (still loading its policy); check "
                   "what the policy loads, or raise BENCH_START_TIMEOUT_S for a slow load"], err
    assert time.monotonic() - t0 < 60 and not out.exists()


def test_a_worker_dying_mid_message_costs_only_its_episode(tmp_path):
    """A worker that dies half-way through writing to the parent (killed mid-write) leaves a
    torn message. Its own pipe reads as closed: the episode is retried on a new worker and the
    other worker goes on. (With one queue shared by all workers the parent blocked for good.)"""
    out = tmp_path / "r"
    p = run_bench(*base(out, "tests.faulty:TornWriteOncePolicy", 4, "--policy-arg",
                        f"marker_dir={tmp_path}", "--workers", "2"), timeout=240)
    assert p.returncode == 0, p.stderr
    rs = rows(out)
    assert sorted(int(r["init_state"]) for r in rs) == [0, 1, 2, 3]
    assert all(r["status"] == "ok" for r in rs)
    assert [r["attempt"] for r in rs if r["init_state"] == "0"] == ["2"]
    att = attempts(out)
    assert len(att) == 1 and att[0]["error"].startswith("worker: process died (exit code 9)")


def test_hung_policy_hits_the_watchdog(tmp_path):
    out = tmp_path / "r"
    p = run_bench(*base(out, "tests.faulty:HangOncePolicy", 2, "--policy-arg",
                        f"marker_dir={tmp_path}", "--episode-timeout", "30"))
    assert p.returncode == 0, p.stderr
    rs = rows(out)
    assert len(rs) == 2 and all(r["status"] == "ok" for r in rs)
    att = attempts(out)
    assert len(att) == 1 and att[0]["error"].startswith("timeout: episode exceeded 30 s")


def test_truncated_csv_is_repaired_and_completed(tmp_path):
    out = tmp_path / "r"
    args = base(out, "random", 3)
    run_bench(*args, check=True)
    p = out / "episodes.csv"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) - 20])  # the last row torn mid-write
    res = run_bench(*args, check=True)
    assert "torn line" in res.stderr
    rs = rows(out)
    assert len(rs) == 3 and len({r["episode_key"] for r in rs}) == 3
    assert (out / "episodes.csv.torn").exists()


def test_second_run_on_same_dir_refuses_but_shards_share_it(tmp_path):
    out = tmp_path / "r"
    args = base(out, "random", 4)
    args[args.index("--max-steps") + 1] = "60"
    first = subprocess.Popen(bench_cmd(*args), cwd=ROOT, stderr=subprocess.PIPE,
                             stdout=subprocess.DEVNULL, start_new_session=True, text=True)
    try:
        wait_for_rows(out, 0)
        p = run_bench(*args)
        assert p.returncode == 2 and "in use by another run" in p.stderr
    finally:
        os.killpg(first.pid, signal.SIGKILL)
        first.wait()
    # Shards of one plan write side by side and together hold every key once.
    sh = tmp_path / "sharded"
    procs = [subprocess.Popen(bench_cmd(*base(sh, "random", 3, "--shard", f"{i}/2")), cwd=ROOT,
                              stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    for pr in procs:
        assert pr.wait(timeout=600) == 0, pr.stderr.read()
    keys = []
    for f in sorted(sh.glob("episodes*.csv")):
        with open(f, newline="") as fh:
            keys += [r["episode_key"] for r in csv.DictReader(fh)]
    assert len(keys) == 3 and len(set(keys)) == 3
    rep = run_bench("report", str(sh), "--format", "json", check=True).stdout
    assert '"episodes": 3' in rep


def test_sim_instability_is_an_infra_error(libero_env, spatial_task0):
    from bench.core.errors import EpisodeError
    from bench.sim.libero import load_init_states

    libero_env.reset(seed=0, options={"init_state": load_init_states(
        spatial_task0.init_states_file)[0]})
    libero_env.data.qvel[:] = np.nan
    with pytest.raises(EpisodeError) as e:
        libero_env.step([0, 0, 0, 0, 0, 0, -1])
    assert e.value.phase == "sim_unstable"
    libero_env.reset(seed=0, options={"init_state": load_init_states(
        spatial_task0.init_states_file)[0]})
    libero_env.step([0, 0, 0, 0, 0, 0, -1])  # the next episode is clean again


def test_a_worker_outlives_nothing_but_its_own_parent():
    """die_with_parent compares with the parent's pid it was given, so a worker of a `bench run`
    that is PID 1 (a container without an init) keeps running, and one whose parent is gone
    exits at once."""
    code = ("import os, sys; from bench.execution.worker import die_with_parent; "
            "die_with_parent(int(sys.argv[1])); print('alive')")
    ok = subprocess.run([sys.executable, "-c", code, str(os.getpid())], cwd=ROOT,
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and ok.stdout.strip() == "alive", ok.stderr
    gone = subprocess.run([sys.executable, "-c", code, "999999999"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert gone.returncode == 1 and gone.stdout == ""


def test_a_row_left_in_a_dead_workers_pipe_counts(tmp_path):
    """A worker that wrote its row and then died between the parent's wait() and its health
    check: the row is read and written, not replaced by a 'process died' error."""
    import collections
    import multiprocessing as mp

    from bench.suites.config import RunConfig
    from bench.suites import plan
    from bench.execution.rundir import RunDir, read_rows
    from bench.execution.base import ExecOptions, Progress, Summary
    from bench.execution.local import LocalExecutor
    from bench.execution.worker import base_row

    cfg = RunConfig(policy="random", suite="libero_goal", tasks=(2,), episodes_per_task=1)
    spec = plan(cfg)[0]
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    ex = LocalExecutor(cfg, ExecOptions(out=str(tmp_path / "r"), quiet=True), rd,
                       Summary(planned=1, skipped=0), "egl")
    ex.groups, ex.progress = collections.OrderedDict(), Progress(1, True)
    ctx = mp.get_context("spawn")
    proc = ctx.Process(target=int)  # a real process that has exited
    proc.start()
    proc.join()
    reader, writer = ctx.Pipe(duplex=False)
    row = dict(base_row(spec), status="ok", success=1, steps=5, attempt=1)
    writer.send(("row", 0, row))
    writer.close()
    ex.attempts[spec.episode_key] = 1
    ex.workers[0] = {"proc": proc, "inbox": None, "conn": reader, "ready": True, "since": 0.0,
                     "specs": {spec.episode_key: spec}, "scene": spec.scene}
    assert ex.check_health() == 1
    rd.close()
    got = read_rows(tmp_path / "r" / "episodes.csv")
    assert [(r["status"], r["success"]) for r in got] == [("ok", "1")]
    assert 0 not in ex.workers and reader.closed


def test_an_unreadable_init_state_file_is_the_episodes_error_not_a_dead_worker(tmp_path):
    """A truncated LIBERO-Plus .pruned_init: the episode's row says so (phase reset), and the
    worker lives on, instead of dying with a traceback read as 'process died'."""
    import dataclasses

    from bench.suites.config import RunConfig
    from bench.suites import plan
    from bench.execution.worker import Worker

    bad = tmp_path / "task.pruned_init"
    bad.write_bytes(b"PK\x03\x04 not a whole zip")
    spec = dataclasses.replace(plan(RunConfig(policy="noop", suite="libero_goal", tasks=(2,),
                                              episodes_per_task=1))[0],
                               init_states_file=str(bad))
    w = Worker("noop", {}, "openpi")
    st = w.start(spec, 1)
    assert st.row["status"] == "error" and st.obs is None
    assert st.row["error"].startswith(f"reset: cannot load init states {bad}")
