"""--executor ray on a local Ray instance started by the test: same rows as the local executor."""

import os
import shutil
import socket
import subprocess
import sys

import pytest

from bench.errors import BenchError
from tests.helpers import FAST, rows, run_bench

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
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    subprocess.run([ray_bin, "start", "--head", f"--port={port}", "--num-cpus=2",
                    "--include-dashboard=false", "--disable-usage-stats",
                    f"--temp-dir={tmp}", "--node-ip-address=127.0.0.1"],
                   check=True, capture_output=True, env=env, timeout=180)
    yield f"127.0.0.1:{port}"
    subprocess.run([ray_bin, "stop", "--force"], capture_output=True, env=env, timeout=120)


def test_ray_executor_matches_local_and_resumes(tmp_path, ray_cluster):
    common = ["run", "--policy", "random", "--suite", "libero_goal", "--tasks", "2",
              "--episodes-per-task", "3", *FAST]
    run_bench(*common, "--out", str(tmp_path / "local"), check=True)
    p = run_bench(*common, "--out", str(tmp_path / "ray"), "--executor", "ray",
                  "--ray-address", ray_cluster, "--workers", "2", check=True, timeout=600)
    loc, ray = rows(tmp_path / "local"), rows(tmp_path / "ray")
    key = lambda r: r["episode_key"]  # noqa: E731
    assert sorted(map(key, loc)) == sorted(map(key, ray)) and len(ray) == 3
    outcome = {r["episode_key"]: (r["success"], r["steps"], r["status"]) for r in loc}
    assert all(outcome[r["episode_key"]] == (r["success"], r["steps"], r["status"]) for r in ray)
    # Resume: the same command finds everything done.
    p = run_bench(*common, "--out", str(tmp_path / "ray"), "--executor", "ray",
                  "--ray-address", ray_cluster, check=True)
    assert "3 already finished" in p.stderr and len(rows(tmp_path / "ray")) == 3
    # The same report from either executor.
    a = run_bench("report", str(tmp_path / "local"), check=True).stdout
    b = run_bench("report", str(tmp_path / "ray"), check=True).stdout
    assert "| 3 / 3 | 0 | complete |" in b
    assert a.replace(str(tmp_path / "local"), "RUN") == b.replace(str(tmp_path / "ray"), "RUN")


def test_a_worker_that_cannot_start_is_one_line(tmp_path, ray_cluster):
    out = tmp_path / "r"
    p = run_bench("run", "--policy", "random", "--policy-arg", "scale=5", "--suite",
                  "libero_goal", "--tasks", "2", "--episodes-per-task", "1", *FAST, "--out",
                  str(out), "--executor", "ray", "--ray-address", ray_cluster, timeout=600)
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 2 and "Traceback" not in p.stderr and not out.exists()
    assert err == ["error: Bad config for policy 'random': scale must be in (0, 1], got 5"]


def test_an_address_where_nothing_answers_fails_fast(tmp_path):
    p = run_bench("run", "--policy", "random", "--suite", "libero_goal", "--tasks", "2",
                  "--episodes-per-task", "1", *FAST, "--out", str(tmp_path / "r"), "--executor",
                  "ray", "--ray-address", f"127.0.0.1:{free_port()}", timeout=60)
    assert p.returncode == 2 and "nothing answers there" in p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "r").exists()


def test_fingerprint_mismatch_is_refused():
    from bench.ray_executor import check_fingerprint, fingerprint

    mine = fingerprint()
    check_fingerprint(mine, dict(mine))
    with pytest.raises(BenchError, match="different environment.*mujoco"):
        check_fingerprint(mine, {**mine, "mujoco": "3.1.0"})
    with pytest.raises(BenchError, match="renderer"):
        check_fingerprint(mine, {**mine, "renderer": "osmesa" if mine["renderer"] != "osmesa" else "egl"})
