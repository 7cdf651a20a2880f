"""``bench view``: it picks a run dir's recordings (all, a task's, one episode's), starts rerun's
web viewer on a loopback port where there is no display, serving exactly those files, stops it
with itself, and says in one line what it cannot open."""

import os
import signal
import socket
import subprocess
import time
import urllib.request

import pytest

from tests.helpers import FAST, ROOT, bench_cmd, rows, run_bench

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A run dir with the recordings of two episodes, one each of libero_goal tasks 2 and 3."""
    out = tmp_path_factory.mktemp("view") / "r"
    p = run_bench("run", "--policy", "noop", "--suite", "libero_goal", "--tasks", "2,3",
                  "--episodes-per-task", "1", *FAST, "--record", "rerun", "--out", str(out))
    assert p.returncode == 0, p.stderr
    return out, {r["task_id"]: r["episode_key"] for r in rows(out)}


def view(*args, env=None):
    return subprocess.run(bench_cmd("view", *map(str, args)), capture_output=True, text=True,
                          timeout=120, cwd=ROOT, env=env or dict(os.environ))


def listed(p) -> list[str]:
    assert p.returncode == 0, p.stderr
    return [os.path.basename(x) for x in p.stdout.split()]


def test_it_picks_the_recordings_asked_for(recorded):
    out, key = recorded
    assert sorted(listed(view(out, "--list"))) == sorted(f"{k}.rrd" for k in key.values())
    assert listed(view(out, "--list", "--task", "3")) == [f"{key['3']}.rrd"]
    assert listed(view(out, "--list", "--task", "libero_goal:2")) == [f"{key['2']}.rrd"]
    assert listed(view(out, "--list", "--episode", key["3"][:6])) == [f"{key['3']}.rrd"]
    assert listed(view(out, "--list", "--episode", key["2"].upper())) == [f"{key['2']}.rrd"]


@pytest.mark.parametrize("args, msg", [
    (["--episode", "ffffffffffffffff"], "no episode of .* has that key"),
    (["--task", "7"], "--task 7: no recording of that task"),
    (["--task", "two"], "--task must be a task id"),
    (["--episode", ""], "--episode is empty"),
    (["--port", "70000"], "--port must be in 0..65535"),
])
def test_what_it_cannot_open_is_one_line(recorded, args, msg):
    import re

    out, _ = recorded
    p = view(out, *args)
    assert p.returncode == 2 and p.stdout == "", p
    assert len(p.stderr.splitlines()) == 1 and re.search(msg, p.stderr), p.stderr


def test_a_run_dir_without_recordings_or_no_run_dir_is_one_line(tmp_path):
    out = tmp_path / "r"
    run_bench("run", "--policy", "noop", "--suite", "libero_goal", "--tasks", "2",
              "--episodes-per-task", "1", *FAST, "--out", str(out), check=True)
    for d, msg in ((out, "holds no recordings .* --record rerun"),
                   (tmp_path, "is not a run dir \\(no manifest.json\\)"),
                   (tmp_path / "gone", "is not a directory")):
        p = view(d)
        assert p.returncode == 2 and len(p.stderr.splitlines()) == 1, p.stderr
        assert __import__("re").search(msg, p.stderr), p.stderr


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(x) for x in f.read().split()]


def cmdline(pid: int) -> list[str]:
    with open(f"/proc/{pid}/cmdline", "rb") as f:
        return [x.decode() for x in f.read().split(b"\0") if x]


def answers(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as r:
            return r.status == 200 and b"Rerun" in r.read()
    except OSError:
        return False


def test_without_a_display_it_serves_the_web_viewer_and_stops_with_it(recorded, tmp_path):
    out, key = recorded
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    err = open(tmp_path / "stderr", "w+")
    proc = subprocess.Popen(bench_cmd("view", str(out), "--episode", key["3"], "--port",
                                      str(port)), stderr=err, cwd=ROOT, env=env)
    try:
        deadline = time.time() + 90
        while not answers(port):
            assert proc.poll() is None, open(tmp_path / "stderr").read()
            assert time.time() < deadline, "the web viewer never answered"
            time.sleep(0.5)
        text = open(tmp_path / "stderr").read()
        assert f"bench view: 1 recording of {out} at http://127.0.0.1:{port}/?url=" in text
        assert "(no DISPLAY: the web viewer)" in text
        (viewer,) = children(proc.pid)
        argv = cmdline(viewer)
        assert os.path.basename(argv[0]) == "rerun" and "--serve-web" in argv
        assert argv[argv.index("--bind") + 1] == "127.0.0.1"
        assert [a for a in argv if a.endswith(".rrd")] == [
            str(out / "recordings" / f"{key['3']}.rrd")]
        relay = int(argv[argv.index("--port") + 1])
        assert f"127.0.0.1%3A{relay}%2Frelay" in text
        with socket.create_connection(("127.0.0.1", relay), timeout=5):
            pass  # the recording's server listens too
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
        deadline = time.time() + 10
        while os.path.exists(f"/proc/{viewer}") and time.time() < deadline:
            time.sleep(0.2)
        assert not os.path.exists(f"/proc/{viewer}") or open(
            f"/proc/{viewer}/stat").read().split()[2] == "Z"
        assert not answers(port)
    finally:
        if proc.poll() is None:
            proc.kill()
        err.close()
