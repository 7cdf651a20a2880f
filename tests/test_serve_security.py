"""bench serve against hostile peers (issue 28): each test is one finding of the security review,
run on loopback against a real `bench serve` process."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.core.errors import BenchError  # noqa: E402
from policies import codec, make_policy  # noqa: E402
from policies.remote import ws_connect  # noqa: E402
from tests.standins.serving import RawPeer, ServeProcess, rss_mb, ws_frame  # noqa: E402

STANDIN = "tests.standins.serving:"


def serve(tmp_path, *args, policy="Instant", env=None):
    return ServeProcess("--policy", STANDIN + policy if ":" not in policy else policy, *args,
                        log=tmp_path / f"serve{len(list(tmp_path.glob('serve*.log')))}.log",
                        env=env)


def client(srv, key=None):
    conn = ws_connect(srv.url, max_size=None, open_timeout=10,
                      additional_headers={"Authorization": f"Api-Key {key}"} if key else None)
    assert isinstance(codec.decode(conn.recv(timeout=10)), dict)  # the metadata frame
    return conn


def vector_obs(x=0.0, **over):
    obs = {"eef_pos": np.array([x, 0, 0]), "eef_quat": np.array([0, 0, 0, 1.0]),
           "gripper_qpos": np.zeros(2), "joint_pos": np.zeros(7), "prompt": "x"}
    obs.update(over)
    return obs


def round_trip(conn, obs=None) -> float:
    t = time.perf_counter()
    conn.send(codec.encode(obs or vector_obs()))
    reply = conn.recv(timeout=5)
    assert not isinstance(reply, str), reply
    return time.perf_counter() - t


def serve_cli(*args, timeout=60, **kw):
    return subprocess.run([sys.executable, "-m", "policies.serve", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout, **kw)


def one_line_error(proc, match: str) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    err = proc.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert match in err, err


# --- 1. one frame stalls every client ----------------------------------------------------------
def test_a_frame_of_millions_of_empty_maps_stalls_no_other_client(tmp_path):
    """16 MiB of 0x80 (an array of ~16M empty maps) once took the server 10 s and 1.2 GiB,
    every other client waiting: it is refused at its array header now, and the honest client's
    round trips stay fast meanwhile."""
    srv = serve(tmp_path)
    try:
        honest = client(srv)
        for _ in range(5):
            round_trip(honest)
        peak0 = rss_mb(srv.proc.pid, "VmHWM")
        n = (16 << 20) - 64
        bomb = ws_frame(b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n)
        attacker = RawPeer(srv.port)
        assert attacker.status == 101
        replies = []

        def attack():
            attacker.send(bomb)
            replies.extend(attacker.read_messages(2))  # the metadata frame, then the answer

        t = threading.Thread(target=attack, daemon=True)
        t.start()
        rtts = []
        deadline = time.monotonic() + 20
        while (t.is_alive() or len(rtts) < 20) and time.monotonic() < deadline:
            rtts.append(round_trip(honest))
        t.join(10)
        assert len(replies) == 2 and replies[1][0] == 1, replies  # a text error frame
        assert b"exceeds max_array_len" in replies[1][1], replies[1][1][:300]
        assert max(rtts) < 0.5, f"honest round trips up to {max(rtts) * 1e3:.0f} ms"
        grew = rss_mb(srv.proc.pid, "VmHWM") - peak0
        assert grew < 200, f"the server's peak memory grew {grew:.0f} MiB"
        round_trip(honest)
        honest.close()
        attacker.close()
    finally:
        srv.stop()


def test_frames_past_an_element_limit_are_refused_and_the_connection_stays_usable(tmp_path):
    """Many small containers (each under msgpack's per-object limits) add up to the frame's
    element limit; a frame past it is refused in one line, and the connection goes on."""
    import msgpack

    srv = serve(tmp_path)
    try:
        conn = client(srv)
        for frame, match in [
                (msgpack.packb([[0] * 1000] * 1000), "more than 4,096 elements"),
                (msgpack.packb({"x": "y" * (65 << 10)}), "exceeds max_str_len"),
                (msgpack.packb({str(i): i for i in range(300)}), "exceeds max_map_len"),
                (b"\xc7\x01\x05\x00", "exceeds max_ext_len")]:
            conn.send(frame)
            reply = conn.recv(timeout=10)
            assert isinstance(reply, str) and match in reply and "\n" not in reply, reply
        round_trip(conn)
        conn.close()
    finally:
        srv.stop()


# --- 2. connections are not bounded ------------------------------------------------------------
def test_past_max_connections_the_next_one_is_told_why(tmp_path):
    import urllib.request

    srv = serve(tmp_path, "--max-connections", "3")
    try:
        held = [RawPeer(srv.port) for _ in range(3)]
        assert [p.status for p in held] == [101] * 3
        extra = RawPeer(srv.port)
        while extra._fill():  # the refusal's body, up to the server's close
            pass
        assert extra.status == 503, extra.head
        assert b"--max-connections 3" in extra.buf, extra.buf
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=10) as r:
            assert r.status == 200  # the health check is answered at the limit too
        with pytest.raises(BenchError, match=r"HTTP 503: Service Unavailable: .*--max-conn"):
            make_policy("remote", {"url": srv.url, "retries": 0, "connect_wait": 0})
        held.pop().close()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            p = RawPeer(srv.port)
            if p.status == 101:
                break
            p.close()
            time.sleep(0.05)
        assert p.status == 101  # a slot freed is a slot again
        for p in held + [p, extra]:
            p.close()
        assert "--max-connections limit" in srv.log.read_text()
    finally:
        srv.stop()


def test_an_idle_connection_is_closed_with_a_reason_and_a_busy_one_is_not(tmp_path):
    from websockets.exceptions import ConnectionClosed

    srv = serve(tmp_path, "--idle-timeout", "1")
    try:
        idle, busy = client(srv), client(srv)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.5:
            round_trip(busy)
            time.sleep(0.2)
        with pytest.raises(ConnectionClosed) as e:
            idle.recv(timeout=5)
        assert e.value.rcvd is not None and "idle for 1 s" in e.value.rcvd.reason
        round_trip(busy)  # 2.5 s old, never idle for 1 s
        busy.close()
    finally:
        srv.stop()


def test_a_peer_that_answers_no_ping_is_dropped(tmp_path):
    srv = serve(tmp_path, "--ping-interval", "0.5", "--idle-timeout", "0")
    try:
        peer = RawPeer(srv.port, pong=False)  # reads, but never answers a ping
        t0 = time.monotonic()
        opcodes = []
        while (f := peer.read_frame()) is not None and time.monotonic() - t0 < 10:
            opcodes.append(f[0])
        assert 9 in opcodes and time.monotonic() - t0 < 5, opcodes  # pinged, then dropped
        peer.close()
    finally:
        srv.stop()


def test_a_client_that_floods_a_busy_server_pins_a_bounded_amount_of_memory(tmp_path):
    """While the policy is busy, frames queue up: websockets once buffered 16 of them per
    connection (~300 MiB at the default frame limit); now one, then it stops reading."""
    srv = serve(tmp_path, "--max-frame-bytes", str(8 << 20), policy="Slow")  # 1 s per request
    try:
        peer = RawPeer(srv.port)
        base = rss_mb(srv.proc.pid)
        big = ws_frame(b"\xc1" * (6 << 20))

        def flood():
            try:
                peer.send(ws_frame(codec.encode(vector_obs())) + big * 16)
            except OSError:
                pass

        threading.Thread(target=flood, daemon=True).start()
        time.sleep(0.8)  # inside the request's second
        grew = rss_mb(srv.proc.pid) - base
        peer.close()
        assert grew < 40, f"the server holds {grew:.0f} MiB of one client's frames"
    finally:
        srv.stop()


@pytest.mark.parametrize("args, match", [
    (["--max-frame-bytes", str(10 ** 12)], "--max-frame-bytes must be in 1024..268435456"),
    (["--max-frame-bytes", "10"], "--max-frame-bytes must be in"),
    (["--max-connections", "0"], "--max-connections must be in 1..65536"),
    (["--idle-timeout", "-1"], "--idle-timeout must be a number of seconds >= 0"),
    (["--ping-interval", "nan"], "--ping-interval must be a number of seconds >= 0"),
])
def test_absurd_limits_are_refused_at_startup_in_one_line(args, match):
    one_line_error(serve_cli("--policy", "noop", "--port", "0", *args), match)


def test_more_connections_than_descriptors_is_refused_at_startup():
    def low_limit():
        resource.setrlimit(resource.RLIMIT_NOFILE, (256, 256))

    proc = serve_cli("--policy", "noop", "--port", "0", "--max-connections", "1000",
                     preexec_fn=low_limit)
    one_line_error(proc, "lower --max-connections to 128 or raise the limit")


# --- 3. what a client learns -------------------------------------------------------------------
def test_a_policy_error_is_one_line_for_the_client_and_a_traceback_in_the_log(tmp_path):
    srv = serve(tmp_path, policy="Exploding")
    try:
        conn = client(srv)
        conn.send(codec.encode(vector_obs(prompt="explode")))
        reply = conn.recv(timeout=10)
        assert reply == "error in policy inference: RuntimeError: model exploded", reply
        round_trip(conn)  # the connection goes on
        conn.close()
        log = srv.log.read_text()
        assert "Traceback" in log and "in _forward" in log and "policy error" in log
    finally:
        srv.stop()
    assert str(REPO) not in reply and "Traceback" not in reply


def test_two_authorization_headers_are_a_400_without_a_traceback(tmp_path):
    srv = serve(tmp_path, "--api-key", "k1")
    try:
        twice = RawPeer(srv.port, "Authorization: Api-Key k1\r\nAuthorization: Api-Key k1\r\n")
        assert twice.status == 400, twice.head
        assert RawPeer(srv.port, "Authorization: Api-Key k1\r\n").status == 101
        assert RawPeer(srv.port, "Authorization: Api-Key k2\r\n").status == 401
        time.sleep(0.2)
        log = srv.log.read_text()
        assert "Traceback" not in log and "failed" not in log, log[-2000:]
    finally:
        srv.stop()


def test_serving_beyond_loopback_needs_a_key_or_allow_unauthenticated():
    """Refused before anything binds (192.0.2.1 is TEST-NET); with a key or the flag the check
    lets it through (checked without binding: nothing listens beyond loopback in this test)."""
    from policies.serve import check_bind

    env = {k: v for k, v in os.environ.items() if k != "BENCH_API_KEY"}
    one_line_error(serve_cli("--policy", "noop", "--port", "0", "--host", "192.0.2.1", env=env),
                   "no API key is set: give one (--api-key-file PATH or $BENCH_API_KEY), or "
                   "pass --allow-unauthenticated")
    one_line_error(serve_cli("--policy", "noop", "--port", "0", "--host", "", env=env),
                   "--host '' serves on every interface")
    for host in ("0.0.0.0", "::", "192.168.1.2", "myhost"):
        with pytest.raises(BenchError, match="--allow-unauthenticated"):
            check_bind(host, None, False)
        check_bind(host, "a-key", False)
        check_bind(host, None, True)
    check_bind("127.0.0.1", None, False)


def test_which_hosts_are_loopback():
    from policies.serve import is_loopback

    assert all(map(is_loopback, ["127.0.0.1", "127.0.0.2", "::1", "localhost"]))
    assert not any(map(is_loopback, ["", "0.0.0.0", "::", "192.168.1.2", "myhost"]))


# --- 4. one client fails a batch ---------------------------------------------------------------
def _concurrently(srv, observations):
    conns = [client(srv) for _ in observations]
    out = [None] * len(conns)

    def ask(i):
        conns[i].send(codec.encode(observations[i]))
        out[i] = conns[i].recv(timeout=20)

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(len(conns))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    for c in conns:
        c.close()
    return [r if isinstance(r, str) else codec.decode(r) for r in out]


def test_one_bad_request_fails_only_its_own_client_in_a_batch(tmp_path):
    srv = serve(tmp_path, "--max-batch", "4", "--max-wait-ms", "300", policy="Stacking")
    try:
        out = _concurrently(srv, [vector_obs(0.1), vector_obs(0.2),
                                  vector_obs(0.3, eef_pos=np.zeros(5)),
                                  vector_obs(0.4, gripper_qpos=np.array([np.nan, 0]))])
        assert "eef_pos must be 3 finite numbers, got [5]" in out[2], out[2]
        assert "gripper_qpos must be 2 finite numbers, got non-finite values" in out[3], out[3]
        for i in (0, 1):
            assert (out[i]["actions"] == 0.1 * (i + 1)).all(), out[i]
        # a request the checks pass but the policy refuses: rerun alone, it fails alone
        out = _concurrently(srv, [vector_obs(0.1), vector_obs(0.2, prompt="poison"),
                                  vector_obs(0.3), vector_obs(0.4)])
        assert out[1] == "error in policy inference: ValueError: the tokenizer cannot take " \
                         "'poison'", out[1]
        assert [(out[i]["actions"] == x).all() for i, x in ((0, .1), (2, .3), (3, .4))] == [1] * 3
        assert max(out[i]["server_timing"]["batch_size"] for i in (0, 2, 3)) > 1  # batched
    finally:
        srv.stop()


@pytest.mark.parametrize("key, value, match", [
    ("eef_quat", np.zeros(3), "eef_quat must be 4 finite numbers, got [3]"),
    ("joint_pos", np.full(7, np.inf), "joint_pos must be 7 finite numbers, got non-finite"),
    ("eef_pos", "abc", "eef_pos must be 3 finite numbers"),
    ("eef_pos", {"a": 1}, "eef_pos must be 3 finite numbers, got dict"),
    ("observation/state", {"a": 1}, "observation/state must be 8 finite numbers"),
])
def test_the_policy_contracts_vectors_are_checked(key, value, match):
    from policies.serve import wire_to_obs

    with pytest.raises(ValueError) as e:
        wire_to_obs(vector_obs(**{key: value}), need_images=False)
    assert match in str(e.value)


# --- 6. secrets: the server's key --------------------------------------------------------------
def test_serve_takes_its_key_from_a_file_or_the_environment(tmp_path):
    from websockets.exceptions import InvalidStatus

    keyfile = tmp_path / "key"
    keyfile.write_text("file-key\n")
    for args, env, key in [(["--api-key-file", str(keyfile)], None, "file-key"),
                           ([], {"BENCH_API_KEY": "env-key"}, "env-key")]:
        srv = serve(tmp_path, *args, env=env)
        try:
            round_trip(client(srv, key))
            with pytest.raises(InvalidStatus) as e:
                client(srv, "wrong")
            assert e.value.response.status_code == 401
        finally:
            srv.stop()
    one_line_error(serve_cli("--policy", "noop", "--api-key-file", str(tmp_path / "none")),
                   "cannot read the API key from --api-key-file")
    one_line_error(serve_cli("--policy", "noop", "--api-key-file", str(keyfile), "--api-key",
                             "x"), "--api-key and --api-key-file both give the key; give one")
