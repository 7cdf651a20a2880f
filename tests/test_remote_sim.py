"""``remote`` runs real LIBERO episodes against ``bench serve`` in another process."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from policies import codec  # noqa: E402
from tests.standins.serving import FakeServer, ServeProcess  # noqa: E402

BENCH = [sys.executable, "-c", "import sys; from bench.cli import main; sys.exit(main())"]


def bench_run(url, out, *extra, env=None):
    args = ["run", "--policy", "remote", "--url", url, "--suite", "libero_spatial", "--tasks",
            "0", "--episodes-per-task", "1", "--max-steps", "10", "--wait-steps", "2",
            "--image-size", "64", "--out", str(out), "--quiet", *extra]
    return subprocess.run(BENCH + args, cwd=REPO, capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, **(env or {})))


@pytest.mark.sim
def test_remote_episode_against_bench_serve(tmp_path):
    key = {"BENCH_API_KEY": "sim-key"}
    srv = ServeProcess("--policy", "random", log=tmp_path / "serve.log", env=key)
    try:
        proc = bench_run(srv.url, tmp_path / "run", env=key)
    finally:
        srv.stop()
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = list(csv.DictReader((tmp_path / "run" / "episodes.csv").open()))
    assert len(rows) == 1 and rows[0]["status"] == "ok", rows[0]["error"]
    assert rows[0]["policy"] == "remote" and rows[0]["steps"] == "10"
    assert float(rows[0]["policy_s"]) > 0


@pytest.mark.sim
def test_lost_connection_restarts_the_episode_cleanly(tmp_path):
    """The first connection dies at its first request; the runner retries the episode."""
    state = {"connections": 0, "requests": 0}
    lock = threading.Lock()

    def handler(conn):
        with lock:
            state["connections"] += 1
            first = state["connections"] == 1
        conn.send(codec.encode({"name": "flaky"}))
        for msg in conn:
            obs = codec.decode(msg)
            assert obs["observation/image"].shape == (224, 224, 3)
            if first:
                conn.close()
                return
            with lock:
                state["requests"] += 1
            conn.send(codec.encode({"actions": np.tile([0, 0, 0, 0, 0, 0, -1.0], (5, 1))}))

    srv = FakeServer(handler)
    try:
        proc = bench_run(srv.url, tmp_path / "run", "--retries", "2")
    finally:
        srv.stop()
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = list(csv.DictReader((tmp_path / "run" / "episodes.csv").open()))
    assert len(rows) == 1 and rows[0]["status"] == "ok" and rows[0]["attempt"] == "2"
    assert rows[0]["steps"] == "10" and state["requests"] == 2  # a fresh episode, 2 chunks of 5
    failed = list(csv.DictReader((tmp_path / "run" / "attempts.csv").open()))
    assert len(failed) == 1 and "lost connection" in failed[0]["error"]


@pytest.mark.sim
def test_a_reconnect_that_finds_another_model_stops_the_run(tmp_path):
    """The first connection dies at its first request; the reconnect finds another model behind
    the URL. Every later episode would find it too, so the run stops with one line (the rows so
    far kept) instead of filling episodes.csv with error rows."""
    state = {"connections": 0}
    lock = threading.Lock()

    def handler(conn):
        with lock:
            state["connections"] += 1
            first = state["connections"] == 1
        conn.send(codec.encode({"name": "v1" if first else "v2"}))
        for msg in conn:
            conn.close()
            return

    srv = FakeServer(handler)
    try:
        proc = bench_run(srv.url, tmp_path / "run", "--retries", "2", "--episodes-per-task", "2")
    finally:
        srv.stop()
    assert proc.returncode == 2, proc.stderr[-3000:]
    err = proc.stderr.strip().splitlines()
    assert "changed: its metadata frame differs" in err[-1] and "Traceback" not in proc.stderr
    assert not list(csv.DictReader((tmp_path / "run" / "episodes.csv").open()))
    failed = list(csv.DictReader((tmp_path / "run" / "attempts.csv").open()))
    assert len(failed) == 1 and "lost connection" in failed[0]["error"]
    assert state["connections"] == 2  # no episode went on against the other model


@pytest.mark.sim
def test_another_server_behind_the_same_url_is_refused(tmp_path):
    """Shard 0 ran against a server of `random`; shard 1 finds `noop` on the same port: its
    rows would mix two policies under one label, so the run dir refuses them."""
    out, plan = tmp_path / "run", ("--episodes-per-task", "2")
    first = ServeProcess("--policy", "random", log=tmp_path / "a.log")
    try:
        proc = bench_run(first.url, out, *plan, "--shard", "0/2")
    finally:
        first.stop()
    assert proc.returncode == 0, proc.stderr[-3000:]
    second = ServeProcess("--policy", "noop", log=tmp_path / "b.log", port=first.port)
    try:
        proc = bench_run(first.url, out, *plan, "--shard", "1/2")
    finally:
        second.stop()
    assert proc.returncode == 2 and "written by another policy" in proc.stderr, proc.stderr[-2000:]
    assert "server" in proc.stderr and "Traceback" not in proc.stderr
    shard1 = out / "episodes.shard1of2.csv"
    assert not shard1.exists() or len(shard1.read_text().splitlines()) <= 1
