"""--executor ray on a local Ray instance started by the test: same rows as the local executor."""

import csv
import json
import os
import secrets
import shlex
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from bench.core.errors import BenchError
from tests.helpers import (FAST, ROOT, assert_all_ok_with_init0_retried, bench_cmd, rows,
                           run_bench)

pytestmark = pytest.mark.sim


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    ray_bin = os.path.join(os.path.dirname(sys.executable), "ray")
    if not os.path.exists(ray_bin):
        ray_bin = shutil.which("ray")
    port = free_port()
    tmp = tmp_path_factory.mktemp("ray")
    # Recent Ray (2.61) turns token authentication on by default: the head and every client need the
    # same token. The test makes its own (not ~/.ray/auth_token) and hands it to the bench runs
    # through RAY_AUTH_TOKEN_PATH, as a user would with a real cluster's token.
    token = tmp / "auth_token"
    token.write_text(secrets.token_hex(32))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RAY_AUTH_TOKEN_PATH", str(token))
        mp.setenv("RAY_USAGE_STATS_ENABLED", "0")
        # what the WAM stand-in models loaded in the cluster's actors do (they inherit the
        # environment of `ray start`, not of the bench run)
        mp.setenv("WAM_STANDIN_LOG", str(tmp / "standin_calls.jsonl"))
        p = subprocess.run([ray_bin, "start", "--head", f"--port={port}", "--num-cpus=3",
                            "--include-dashboard=false", "--disable-usage-stats",
                            f"--temp-dir={tmp}", "--node-ip-address=127.0.0.1"],
                           capture_output=True, text=True, env=dict(os.environ), timeout=180)
        assert p.returncode == 0, f"ray start failed:\n{p.stdout}\n{p.stderr}"
        yield f"127.0.0.1:{port}"
        subprocess.run([ray_bin, "stop", "--force"], capture_output=True, env=dict(os.environ),
                       timeout=120)


def frames(video: Path) -> list:
    import cv2

    cap, out = cv2.VideoCapture(str(video)), []
    while True:
        ok, frame = cap.read()
        if not ok:
            return out
        out.append(frame)


def test_ray_executor_matches_local_and_resumes(tmp_path, ray_cluster):
    common = ["run", "--policy", "random", "--suite", "libero_goal", "--tasks", "2",
              "--episodes-per-task", "3", "--video", *FAST]
    scratch = Path(tempfile.gettempdir())
    before = set(scratch.glob("bench-videos-*"))
    run_bench(*common, "--out", str(tmp_path / "local"), check=True)
    p = run_bench(*common, "--out", str(tmp_path / "ray"), "--executor", "ray",
                  "--ray-address", ray_cluster, "--workers", "2", check=True, timeout=600)
    loc, ray = rows(tmp_path / "local"), rows(tmp_path / "ray")
    key = lambda r: r["episode_key"]  # noqa: E731
    assert sorted(map(key, loc)) == sorted(map(key, ray)) and len(ray) == 3
    outcome = {r["episode_key"]: (r["success"], r["steps"], r["status"]) for r in loc}
    assert all(outcome[r["episode_key"]] == (r["success"], r["steps"], r["status"]) for r in ray)
    assert {r["worker"] for r in ray} == {"0", "1"} and not any(r["flags"] for r in ray)
    # The actors recorded the videos on their node and sent them with their rows: the driver
    # saved them in the run dir, the same videos as the local executor's, and the actors kept
    # no copy
    vids = {d: sorted((tmp_path / d / "videos").glob("*.mp4")) for d in ("local", "ray")}
    assert [v.name for v in vids["ray"]] == [v.name for v in vids["local"]] and len(vids["ray"]) == 3
    for a, b in zip(vids["local"], vids["ray"]):
        fa, fb = frames(a), frames(b)
        assert len(fa) == 2 + 6 and len(fa) == len(fb)
        assert all((x == y).all() for x, y in zip(fa, fb))
    assert not list((tmp_path / "ray" / "videos" / ".partial").iterdir())
    assert not set(scratch.glob("bench-videos-*")) - before  # folders and their locks
    # Resume: the same command finds everything done.
    p = run_bench(*common, "--out", str(tmp_path / "ray"), "--executor", "ray",
                  "--ray-address", ray_cluster, check=True)
    assert "3 already finished" in p.stderr and len(rows(tmp_path / "ray")) == 3
    # Both manifests name the GL implementation that drew the rows: the parent's for the local
    # executor, the first actor's for Ray (its driver renders nothing).
    man = lambda d: json.loads((tmp_path / d / "manifest.json").read_text())  # noqa: E731
    gl = man("ray")["fingerprint"]["gl"]
    assert gl and gl.count(" | ") == 2 and gl == man("local")["fingerprint"]["gl"], gl
    # The same report from either executor.
    a = run_bench("report", str(tmp_path / "local"), check=True).stdout
    b = run_bench("report", str(tmp_path / "ray"), check=True).stdout
    assert "| 3 / 3 | 0 | complete |" in b
    assert a.replace(str(tmp_path / "local"), "RUN") == b.replace(str(tmp_path / "ray"), "RUN")


def test_videos_reach_a_run_dir_the_actors_cannot_see(tmp_path, ray_cluster):
    """As on a cluster without a shared filesystem: the driver runs in its own mount namespace,
    its run dir on a tmpfs there, which the actors (outside it) cannot see. The videos must
    reach it through the row stream; an actor writing to the run dir's path would leave them
    on its own view of that path instead."""
    private, copy = tmp_path / "private", tmp_path / "copy"
    private.mkdir()
    out = private / "r"
    cmd = bench_cmd("run", "--policy", "random", "--suite", "libero_goal", "--tasks", "2",
                    "--episodes-per-task", "2", "--video", *FAST, "--out", str(out),
                    "--executor", "ray", "--ray-address", ray_cluster, "--workers", "2")
    script = (f"mount -t tmpfs none {shlex.quote(str(private))} && {shlex.join(cmd)} && "
              f"cp -a {shlex.quote(str(out))} {shlex.quote(str(copy))}")
    p = subprocess.run(["unshare", "--map-root-user", "--mount", "sh", "-c", script],
                       capture_output=True, text=True, timeout=600, cwd=ROOT, env=dict(os.environ))
    assert p.returncode == 0, p.stderr
    assert not list(private.rglob("*"))  # the actors' view of the run dir's path: untouched
    rs = rows(copy)
    vids = sorted((copy / "videos").glob("*.mp4"))
    assert len(rs) == 2 and len(vids) == 2 and {r["worker"] for r in rs} == {"0", "1"}
    assert sorted(v.stem.split("_")[-2] for v in vids) == sorted(r["episode_key"][:8] for r in rs)
    assert all(len(frames(v)) == 2 + 6 for v in vids)
    assert not any(r["flags"] for r in rs) and "warning" not in p.stderr, p.stderr


def test_rows_from_another_gl_implementation_are_refused(tmp_path, ray_cluster):
    """A run dir drawn on one GL implementation takes no rows from actors on another: the check
    runs on the actors' own renderer, and the refusal leaves every file as it was."""
    out = tmp_path / "r"
    common = ["run", "--policy", "random", "--suite", "libero_goal", "--tasks", "2",
              "--episodes-per-task", "2", *FAST, "--out", str(out)]
    ray = ["--executor", "ray", "--ray-address", ray_cluster]
    run_bench(*common, *ray, check=True, timeout=600)
    # as if the run had been stopped after its first episode on a node with another driver
    csv = out / "episodes.csv"
    lines = csv.read_text().splitlines(keepends=True)
    csv.write_text("".join(lines[:-1]))
    m = json.loads((out / "manifest.json").read_text())
    m["fingerprint"]["gl"] = "NVIDIA Corporation | NVIDIA H100 80GB HBM3/PCIe/SSE2 | 4.6.0"
    (out / "manifest.json").write_text(json.dumps(m, indent=2, sort_keys=True))
    files = lambda: {p.name: p.read_bytes() for p in out.iterdir()  # noqa: E731
                     if p.is_file() and not p.name.startswith(".")}  # .lock: the holder's pid
    before = files()
    for executor in (ray, []):
        p = run_bench(*common, *executor, timeout=600)
        err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        assert len(err) == 1 and "another environment" in err[0] and "NVIDIA" in err[0], err
        assert files() == before


def test_a_shared_policy_actor_gives_the_rows_of_one_policy_per_worker(tmp_path, ray_cluster,
                                                                      monkeypatch):
    """--ray-policy-actors 1 --workers 2: two env actors interleave their episodes on one loaded
    (stand-in) WAM. Every episode must see exactly the model calls it sees alone on the local
    executor (same noise seeds, same proprio at every query), the model loads once, and the
    policy is described (files fingerprinted) by the actor that loaded it."""
    cluster_log = Path(os.environ["WAM_STANDIN_LOG"])
    cluster_log.write_text("")
    stats = tmp_path / "stats.json"
    stats.write_text(json.dumps({
        "state": {"default": {"global_min": [-1.0] * 8, "global_max": [1.5] * 8}},
        "action": {"default": {"global_min": [-1.0] * 6 + [0.0], "global_max": [1.0] * 7}}}))
    common = ["run", "--policy", "fastwam", "--suite", "libero_spatial", "--tasks", "0,1",
              "--episodes-per-task", "2", "--max-steps", "12", "--wait-steps", "2",
              "--image-size", "64", "--stats", str(stats), "--device", "cpu", "--policy-arg",
              "model_factory=tests.standins.wam_standin:make", "--policy-arg",
              "seed_mode=per_episode", "--quiet"]
    local_log = tmp_path / "local_calls.jsonl"
    monkeypatch.setenv("WAM_STANDIN_LOG", str(local_log))
    run_bench(*common, "--out", str(tmp_path / "local"), check=True, timeout=600)
    run_bench(*common, "--out", str(tmp_path / "ray"), "--executor", "ray", "--ray-address",
              ray_cluster, "--workers", "2", "--ray-policy-actors", "1", check=True, timeout=600)
    loc, ray = rows(tmp_path / "local"), rows(tmp_path / "ray")
    outcome = lambda rs: {r["episode_key"]: (r["success"], r["steps"], r["status"])  # noqa: E731
                          for r in rs}
    assert len(ray) == 4 and outcome(ray) == outcome(loc)
    assert {r["worker"] for r in ray} == {"0", "1"}  # both env actors ran episodes
    events = lambda p: [json.loads(ln) for ln in p.read_text().splitlines()]  # noqa: E731
    calls = lambda p: sorted((e["seed"], e["prompt"], tuple(e["proprio"]))  # noqa: E731
                             for e in events(p) if e["event"] == "call")
    assert len(calls(local_log)) >= 8 and calls(cluster_log) == calls(local_log)
    assert len({c[0] for c in calls(local_log)}) == len(calls(local_log))  # per-episode noise
    assert sum(e["event"] == "load" for e in events(cluster_log)) == 1
    pol = lambda d: json.loads((tmp_path / d / "policy.json").read_text())  # noqa: E731
    assert "stats_path" in pol("ray")["files"] and pol("ray") == pol("local")


def test_a_policy_that_cannot_be_shared_is_refused_a_shared_actor(tmp_path):
    p = run_bench("run", "--policy", "random", "--suite", "libero_goal", "--tasks", "2",
                  "--episodes-per-task", "1", *FAST, "--out", str(tmp_path / "r"), "--executor",
                  "ray", "--workers", "2", "--ray-policy-actors", "1", timeout=60)
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 2 and "Traceback" not in p.stderr and not (tmp_path / "r").exists()
    assert len(err) == 1 and "would share one 'random'" in err[0], err
    assert "pass --ray-policy-actors 2 (one each)" in err[0]


def test_a_lost_policy_actor_is_restarted_and_its_episode_retried(tmp_path, ray_cluster):
    """The shared policy actor dies mid-episode (its node lost, a crash): a new one is started,
    the env actor that held the dead handle is replaced, and only that episode is retried. It
    must not turn the rest of the sweep into error rows."""
    out = tmp_path / "r"
    p = run_bench("run", "--policy", "tests.faulty:CrashOncePolicy", "--policy-arg",
                  f"marker_dir={tmp_path}", "--suite", "libero_goal", "--tasks", "2",
                  "--episodes-per-task", "3", *FAST, "--out", str(out), "--executor", "ray",
                  "--ray-address", ray_cluster, "--ray-policy-actors", "1", timeout=600)
    assert p.returncode == 0, p.stderr
    assert "warning: Ray policy actor 0 died" in p.stderr and "starting a new one" in p.stderr
    rs = rows(out)
    assert sorted(int(r["init_state"]) for r in rs) == [0, 1, 2]
    assert all(r["status"] == "ok" for r in rs)
    assert [r["attempt"] for r in rs if r["init_state"] == "0"] == ["2"]
    att = list(csv.DictReader(open(out / "attempts.csv")))
    assert len(att) == 1 and att[0]["error"].startswith("worker: Ray policy actor died")


def test_a_batch_streams_its_rows_so_a_lost_actor_costs_only_the_running(tmp_path, ray_cluster):
    """--envs-per-worker 2 on Ray: init state 1 ends at its first query (a counted failure);
    the env actor then dies while init state 0 goes on alone. The ended episode's row came back
    as it ended, so only init state 0 is lost and retried. The dead actor's half-written video
    of init state 0 is removed from its node by the actor that replaces it there."""
    out = tmp_path / "r"
    scratch = Path(tempfile.gettempdir())
    before = set(scratch.glob("bench-videos-*"))
    p = run_bench("run", "--policy", "tests.faulty:BatchFaultsPolicy", "--policy-arg",
                  f"marker_dir={tmp_path}", "--policy-arg", "mode=nan_then_crash", "--suite",
                  "libero_goal", "--tasks", "2", "--episodes-per-task", "2", *FAST,
                  "--envs-per-worker", "2", "--video", "--out", str(out), "--executor", "ray",
                  "--ray-address", ray_cluster, timeout=600)
    assert p.returncode == 0, p.stderr
    assert not set(scratch.glob("bench-videos-*")) - before  # the dead actor's too
    assert len(list((out / "videos").glob("*.mp4"))) == 2
    assert not list((out / "videos" / ".partial").iterdir())
    rs = {r["init_state"]: r for r in rows(out)}
    assert rs["1"]["attempt"] == "1" and rs["1"]["error"].startswith("invalid_action")
    assert rs["0"]["attempt"] == "2" and rs["0"]["status"] == "ok"
    att = list(csv.DictReader(open(out / "attempts.csv")))
    assert [a["init_state"] for a in att] == ["0"]
    assert att[0]["error"].startswith("worker: Ray actor died")


def test_a_replacement_that_cannot_start_leaves_the_sweep_to_the_others(tmp_path, ray_cluster):
    """A node lost mid-sweep must not end a 20,000-episode sweep: the env actor that died is
    replaced, its episode is retried; here the replacement cannot start, is given up with a
    warning, and the remaining worker finishes the plan. With no worker left, the run stops with
    one line and keeps every row so far."""
    args = ["run", "--policy", "tests.faulty:CrashThenUnloadablePolicy", "--suite",
            "libero_goal", "--tasks", "2", *FAST, "--executor", "ray", "--ray-address",
            ray_cluster]
    out = tmp_path / "two"
    (tmp_path / "m2").mkdir()
    p = run_bench(*args, "--policy-arg", f"marker_dir={tmp_path / 'm2'}", "--episodes-per-task",
                  "4", "--workers", "2", "--out", str(out), timeout=600)
    assert p.returncode == 0, p.stderr
    assert "warning: replacing Ray worker " in p.stderr and "worker: Ray actor died" in p.stderr
    assert "warning: gave up replacing a Ray worker: " in p.stderr, p.stderr
    att = list(csv.DictReader(open(out / "attempts.csv")))
    assert len(att) == 1 and att[0]["error"].startswith("worker: Ray actor died")
    assert "the policy cannot be loaded any more; going on with 1 workers" in p.stderr
    assert_all_ok_with_init0_retried(out, 4)

    out = tmp_path / "one"
    (tmp_path / "m1").mkdir()
    p = run_bench(*args, "--policy-arg", f"marker_dir={tmp_path / 'm1'}", "--episodes-per-task",
                  "2", "--workers", "1", "--out", str(out), timeout=600)
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert len(err) == 1 and "every Ray env worker was lost" in err[0], err
    assert "2 episodes were not run" in err[0] and "rerun the same command" in err[0]
    att = list(csv.DictReader(open(out / "attempts.csv")))
    assert len(att) == 1 and att[0]["error"].startswith("worker: Ray actor died")
    assert (out / "manifest.json").is_file() and not rows(out)


def test_a_worker_that_cannot_start_is_one_line(tmp_path, ray_cluster):
    out = tmp_path / "r"
    p = run_bench("run", "--policy", "tests.faulty:UnloadablePolicy", "--suite",
                  "libero_goal", "--tasks", "2", "--episodes-per-task", "1", *FAST, "--out",
                  str(out), "--executor", "ray", "--ray-address", ray_cluster, timeout=600)
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 2 and "Traceback" not in p.stderr and not out.exists()
    assert err == ["error: Bad config for policy 'tests.faulty:UnloadablePolicy': injected: the "
                   "checkpoint cannot be loaded"]


def test_a_client_without_the_clusters_token_is_one_line(tmp_path, ray_cluster, monkeypatch):
    import ray

    if not hasattr(ray._raylet, "AuthenticationTokenLoader"):
        pytest.skip(f"Ray {ray.__version__} has no token authentication")
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(tmp_path / "missing_token"))
    (tmp_path / "missing_token").write_text("")
    p = run_bench("run", "--policy", "random", "--suite", "libero_goal", "--tasks", "2",
                  "--episodes-per-task", "1", *FAST, "--out", str(tmp_path / "r"), "--executor",
                  "ray", "--ray-address", ray_cluster, timeout=120)
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 2 and "Traceback" not in p.stderr and not (tmp_path / "r").exists()
    assert len(err) == 1 and "Ray could not connect" in err[0] and "token" in err[0], p.stderr


def test_more_workers_than_the_cluster_can_place_is_one_line(tmp_path, ray_cluster,
                                                             monkeypatch):
    """The cluster has 3 CPUs: a fourth env actor is never placed. The run must say so, not wait
    for it forever."""
    monkeypatch.setenv("BENCH_RAY_START_TIMEOUT_S", "5")
    out = tmp_path / "r"
    p = run_bench("run", "--policy", "random", "--suite", "libero_goal", "--tasks", "2",
                  "--episodes-per-task", "4", *FAST, "--out", str(out), "--executor", "ray",
                  "--ray-address", ray_cluster, "--workers", "4", timeout=300)
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 2 and "Traceback" not in p.stderr and not out.exists(), p.stderr
    assert len(err) == 1 and "did not start within 5 s" in err[0] and "3 CPUs" in err[0]
    # the same for shared policy actors (one CPU each here), before any env actor starts. The
    # three that are placed must load within the limit on a loaded machine (tests run side by
    # side), so it is longer here: the message must name the fourth, the one never placed
    monkeypatch.setenv("BENCH_RAY_START_TIMEOUT_S", "20")
    p = run_bench("run", "--policy", "tests.standins.batch_policy:BatchStandIn", "--policy-arg",
                  f"log={tmp_path / 'batches.jsonl'}", "--suite", "libero_goal", "--tasks", "2", "--episodes-per-task", "4", *FAST, "--out",
                  str(out), "--executor", "ray", "--ray-address", ray_cluster, "--workers", "4",
                  "--ray-policy-actors", "4", timeout=300)
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 2 and "Traceback" not in p.stderr and not out.exists(), p.stderr
    assert err == ["error: Ray policy actor 3 did not start within 20 s (each needs 1 CPU; the "
                   "cluster has 3 CPUs and 0 GPUs); lower --ray-policy-actors or add nodes"], err


def test_an_address_where_nothing_answers_fails_fast(tmp_path):
    p = run_bench("run", "--policy", "random", "--suite", "libero_goal", "--tasks", "2",
                  "--episodes-per-task", "1", *FAST, "--out", str(tmp_path / "r"), "--executor",
                  "ray", "--ray-address", f"127.0.0.1:{free_port()}", timeout=60)
    assert p.returncode == 2 and "nothing answers there" in p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "r").exists()


def test_fingerprint_mismatch_is_refused():
    from bench.core.provenance import check_fingerprint, fingerprint

    from bench.sim.render import gl_info

    mine = fingerprint(gl_info())
    # the GL implementation read from a real context, not just the MUJOCO_GL name
    assert mine["gl"] and mine["gl"].count(" | ") == 2, mine
    assert "gl" not in fingerprint()
    # the image code that draws LIBERO-Plus noise and resizes a remote policy's images is in it
    import platform
    from importlib.metadata import version

    for dist in ("opencv-python-headless", "pillow", "mujoco", "robosuite"):
        assert mine[dist] == version(dist), (dist, mine)
    assert mine["python"] == ".".join(platform.python_version_tuple()[:2])
    check_fingerprint(mine, dict(mine))
    check_fingerprint(mine, {**mine, "gl": "NVIDIA | H100 | 4.6"}, skip=("gl",))
    with pytest.raises(BenchError, match="gl"):
        check_fingerprint(mine, {**mine, "gl": "NVIDIA | H100 | 4.6"})
    with pytest.raises(BenchError, match="different environment.*mujoco"):
        check_fingerprint(mine, {**mine, "mujoco": "3.1.0"})
    with pytest.raises(BenchError, match="renderer"):
        check_fingerprint(mine, {**mine, "renderer": "osmesa" if mine["renderer"] != "osmesa" else "egl"})


def hooked_main(hook: str, argv: list) -> int:
    """`bench` with one fault put into the Ray driver, where no policy can place it (the tests
    below run it as a subprocess, like run_bench: python -c ... HOOK ARGS...). Everything else
    is the real CLI, executor, actors and simulator.

    - ``stall_first_row``: the driver is held up writing the first row (a slow shared
      filesystem) until the other batch's row is back and that batch's deadline has passed;
    - ``kill_idle_actor``: an env actor's process is killed (SIGKILL, as by the OOM killer)
      while it waits, idle, for its second batch;
    - ``kill_every_actor``: every env actor's process is killed before its first batch."""
    import signal
    import time

    from bench import cli
    from bench.execution.ray_executor import RayExecutor

    if hook == "stall_first_row":
        record, once = RayExecutor.record, []

        def stalled(self, spec, row):
            if not once:
                once.append(spec.episode_key)
                t0 = time.time()
                while time.time() - t0 < 120 and not all(
                        self.ray.wait([g], timeout=0, fetch_local=False)[0]
                        and time.time() - st["since"] > self.deadline(len(st["left"])) + 0.5
                        for g, st in list(self.inflight.items())):
                    time.sleep(0.1)
            return record(self, spec, row)

        RayExecutor.record = stalled
    elif hook in ("kill_idle_actor", "kill_every_actor"):
        dispatch, ran, killed = RayExecutor.dispatch, set(), []

        def killing(self, wid):
            if any(self.groups.values()) and (
                    hook == "kill_every_actor" or (wid in ran and not killed)):
                actor = self.actors[wid]
                pid = self.ray.get(actor.__ray_call__.remote(lambda _self: os.getpid()))
                os.kill(pid, signal.SIGKILL)
                t0 = time.time()
                while time.time() - t0 < 30:  # gone before the driver hands it anything
                    try:
                        os.kill(pid, 0)
                    except ProcessLookupError:
                        break
                    time.sleep(0.1)
                time.sleep(1)
                killed.append(wid)
                print(f"test: killed Ray worker {wid} (pid {pid}) while idle", file=sys.stderr)
            before = set(self.inflight)
            dispatch(self, wid)
            if set(self.inflight) - before:
                ran.add(wid)

        RayExecutor.dispatch = killing
    else:
        raise ValueError(hook)
    return cli.main(argv)


def csv_rows(path) -> list:
    """The rows of a CSV the run writes once it has one: none where it is not there."""
    return list(csv.DictReader(open(path))) if Path(path).exists() else []


def run_hooked(hook: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    from tests.helpers import ROOT

    cmd = [sys.executable, "-c", "import sys; from tests.test_ray import hooked_main; "
           "sys.exit(hooked_main(sys.argv[1], sys.argv[2:]))", hook, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                          env=dict(os.environ))


def test_a_row_already_back_is_read_before_the_watchdog_times_its_batch_out(tmp_path,
                                                                           ray_cluster):
    """Two actors' rows are back in the same pass of the driver's loop, and the driver, held up
    writing the first (a slow disk), only gets to the second after that batch's deadline. The
    row that came back in time is read and published; it must not be thrown away for a
    "timeout" row (under --retries 0, the final one) as the local executor would not."""
    out = tmp_path / "r"
    # a batch's deadline counts the actor's first scene build, which another test process
    # beside this one (the suite runs in two) can slow to ~15 s
    timeout = 45
    p = run_hooked("stall_first_row", "run", "--policy", "random", "--suite", "libero_goal",
                   "--tasks", "2", "--episodes-per-task", "2", *FAST, "--out", str(out),
                   "--executor", "ray", "--ray-address", ray_cluster, "--workers", "2",
                   "--retries", "0", "--episode-timeout", str(timeout))
    assert p.returncode == 0, p.stderr
    rs = rows(out)
    assert sorted(r["init_state"] for r in rs) == ["0", "1"]
    assert all(r["status"] == "ok" and r["attempt"] == "1" for r in rs), rs
    assert {r["worker"] for r in rs} == {"0", "1"}  # one episode each, in the same pass
    # both came back in time: the second's batch ran well within its deadline
    assert all(float(r["wall_s"]) < timeout / 2 for r in rs), [r["wall_s"] for r in rs]
    assert "timeout" not in p.stderr and "replacing Ray worker" not in p.stderr, p.stderr
    assert not csv_rows(out / "attempts.csv")


def test_an_actor_that_died_idle_costs_no_attempt(tmp_path, ray_cluster):
    """An env actor dies while idle, between its batches; the driver learns it only when it
    hands that actor the next batch. Nothing of that batch ran: it goes to the replacement
    with no row and no attempt used, as a dead idle worker costs nothing on the local
    executor. And an actor that dies before every first batch cannot loop: the replacement
    that never ran anything is given up, and the run stops with one line, no row written."""
    common = ["run", "--policy", "random", "--suite", "libero_goal", "--tasks", "2", *FAST,
              "--executor", "ray", "--ray-address", ray_cluster, "--workers", "1",
              "--retries", "0", "--episodes-per-task", "2"]
    out = tmp_path / "idle"
    p = run_hooked("kill_idle_actor", *common, "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "test: killed Ray worker 0" in p.stderr, p.stderr
    assert "warning: replacing Ray worker 0 with 1: worker: Ray actor died" in p.stderr
    rs = rows(out)
    assert sorted(r["init_state"] for r in rs) == ["0", "1"]
    assert all(r["status"] == "ok" and r["attempt"] == "1" for r in rs), rs
    assert [r["worker"] for r in sorted(rs, key=lambda r: r["init_state"])] == ["0", "1"]
    assert not csv_rows(out / "attempts.csv")

    out = tmp_path / "every"
    p = run_hooked("kill_every_actor", *common, "--out", str(out))
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert len(err) == 1 and "every Ray env worker was lost" in err[0], err
    assert "2 episodes were not run" in err[0] and "rerun the same command" in err[0]
    assert "before it began an episode" in err[0], err
    assert "warning: gave up replacing a Ray worker: worker 1 " in p.stderr, p.stderr
    assert not out.exists()  # no row of any kind: the run dir it made is removed


def test_traces_and_recordings_reach_a_run_dir_the_actors_cannot_see(tmp_path, ray_cluster):
    """The driver runs in its own mount namespace, its run dir on a tmpfs there that the actors
    cannot see: what reaches it came through the row stream."""
    common = ["run", "--policy", "random", "--suite", "libero_goal", "--tasks", "2",
              "--episodes-per-task", "2", "--record", "rerun", *FAST]
    local = tmp_path / "local"
    run_bench(*common, "--out", str(local), check=True)
    private, copy = tmp_path / "private", tmp_path / "copy"
    private.mkdir()
    out = private / "r"
    scratch = Path(tempfile.gettempdir())
    before = set(scratch.glob("bench-videos-*"))
    cmd = bench_cmd(*common, "--out", str(out), "--executor", "ray",
                    "--ray-address", ray_cluster, "--workers", "2")
    script = (f"mount -t tmpfs none {shlex.quote(str(private))} && {shlex.join(cmd)} && "
              f"cp -a {shlex.quote(str(out))} {shlex.quote(str(copy))}")
    p = subprocess.run(["unshare", "--map-root-user", "--mount", "sh", "-c", script],
                       capture_output=True, text=True, timeout=600, cwd=ROOT, env=dict(os.environ))
    assert p.returncode == 0, p.stderr
    assert not list(private.rglob("*"))  # the actors' view of the run dir's path: untouched
    assert "warning" not in p.stderr, p.stderr
    rs = rows(copy)
    assert len(rs) == 2 and {r["worker"] for r in rs} == {"0", "1"}
    assert not any(r["flags"] for r in rs)
    for sub in ("traces", "recordings"):
        assert not list((copy / sub / ".partial").iterdir())
    from bench.sim import traces
    from bench.sim.recording import entities

    for r in rs:
        key = r["episode_key"]
        a, b = traces.load(local, key), traces.load(copy, key)
        for name in ("action", "eef_pos", "joint_pos", "gripper_qpos", "goal", "done",
                     "query_step", "chunk_offsets", "chunk_actions"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        ent = entities(copy / "recordings" / f"{key}.rrd")
        assert ent["/action"]["rows"] == 8 and ent["/camera/agentview"]["steps"] == {2, 7}
    assert not set(scratch.glob("bench-videos-*")) - before  # the actors kept no copy
