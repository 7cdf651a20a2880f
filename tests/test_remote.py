"""The remote policy against misbehaving peers: garbage, errors, wrong shapes, lost connections."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.core.errors import BenchError, EpisodeError, RunStopped  # noqa: E402
from policies import codec, make_policy  # noqa: E402
from policies.base import EpisodeInfo  # noqa: E402
from tests.standins.serving import FakeServer, ServeProcess, free_port  # noqa: E402

EP = EpisodeInfo("k", "libero_spatial", 0, "x", 42, 0)


def env_obs(size=32):
    s = math.sqrt(0.5)
    return {"agentview_image": np.full((size, size, 3), 10, np.uint8),
            "wrist_image": np.full((size, size, 3), 20, np.uint8),
            "eef_pos": np.array([0.1, 0.2, 0.3]), "eef_quat": np.array([0, 0, s, s]),
            "gripper_qpos": np.array([0.04, -0.04]), "joint_pos": np.zeros(7),
            "instruction": "put the bowl on the plate"}


def scripted(replies, seen=None):
    """A server that sends metadata, then answers the i-th request with replies[i]."""

    def handler(conn):
        conn.send(codec.encode({"name": "fake"}))
        for reply in replies:
            msg = conn.recv()
            if seen is not None:
                seen.append(codec.decode(msg))
            if reply == "close":
                conn.close()
                return
            conn.send(reply)

    return FakeServer(handler)


def remote(url, **kw):
    return make_policy("remote", {"url": url, "retries": 1, "backoff": 0.01, "timeout": 10,
                                  "connect_wait": 0, **kw})


def test_sends_openpi_libero_observation_and_reads_actions():
    seen = []
    srv = scripted([codec.encode({"actions": np.ones((8, 7), np.float32)})], seen)
    try:
        pol = remote(srv.url)
        assert pol.server_metadata == {"name": "fake"}
        pol.reset(EP)
        a = pol.act(env_obs())
        assert a.shape == (8, 7) and a.dtype == np.float64
        obs = seen[0]
        assert set(obs) == {"observation/image", "observation/wrist_image", "observation/state",
                            "prompt"}
        assert obs["observation/image"].shape == (224, 224, 3)  # resized client-side like openpi
        img = obs["observation/image"]
        assert img.dtype == np.uint8 and img[0, 0, 0] == 10
        assert obs["observation/state"].dtype == np.float64
        np.testing.assert_allclose(obs["observation/state"],
                                   [0.1, 0.2, 0.3, 0, 0, math.pi / 2, 0.04, -0.04], atol=1e-12)
        assert obs["prompt"] == "put the bowl on the plate"
        pol.close()
    finally:
        srv.stop()


def test_observation_keys_and_size_are_configurable():
    seen = []
    srv = scripted([codec.encode({"actions": np.zeros(7)})], seen)
    try:
        pol = remote(srv.url, image_key="img", wrist_key="wrist", state_key="s",
                     prompt_key="task", send_size=0)
        assert pol.act(env_obs(32)).shape == (1, 7)
        assert set(seen[0]) == {"img", "wrist", "s", "task"} and seen[0]["img"].shape == (32, 32, 3)
    finally:
        srv.stop()


@pytest.mark.parametrize("reply, match", [
    ("Traceback ...\nValueError: model exploded", "server error.*model exploded"),
    (b"\xc1 not msgpack", "garbage"),
    (codec.encode({"acts": np.zeros((4, 7))}), "no 'actions'"),
    (codec.encode({"actions": np.zeros((4, 6))}), r"shape \[4, 6\]"),
    (codec.encode({"actions": np.zeros((0, 7))}), r"shape \[0, 7\]"),
    (codec.encode({"actions": "left"}), "non-numeric"),
    (codec.encode({"actions": np.zeros(8_000)}), "max_frame_bytes"),
])
def test_bad_replies_give_clear_errors(reply, match):
    srv = scripted([reply])
    try:
        pol = remote(srv.url, max_frame_bytes=32_000)
        with pytest.raises(EpisodeError, match=match) as e:
            pol.act(env_obs())
        assert e.value.phase == "policy"
    finally:
        srv.stop()


def test_no_server_is_a_clear_error_after_bounded_retries():
    with pytest.raises(BenchError, match=r"cannot connect to ws://127.0.0.1:\d+ after 2 tries"):
        remote(f"ws://127.0.0.1:{free_port()}")
    with pytest.raises(BenchError, match="--url"):
        make_policy("remote", {"url": "http://x"})


def test_a_server_that_comes_up_late_is_waited_for(capsys):
    """Refused for ~1.5 s (an openpi server loads its model before it listens): waited for up
    to connect_wait, with one note; without the wait, two tries and a clear error."""
    import threading
    import time

    port = free_port()
    late = []
    timer = threading.Timer(1.5, lambda: late.append(scripted_on(port, [])))
    t0 = time.monotonic()
    timer.start()
    try:
        pol = remote(f"ws://127.0.0.1:{port}", connect_wait=30)
        assert pol.server_metadata == {"name": "fake"} and time.monotonic() - t0 >= 1.4
        err = capsys.readouterr().err
        assert err.count("is not up yet") == 1 and "waiting for it up to 30 s" in err
    finally:
        timer.join()
        for srv in late:
            srv.stop()


def test_http_5xx_is_waited_through_and_4xx_is_not():
    """A proxy answers 503 while the model behind it loads: waited through; 404 fails at once."""
    import http

    answers = [http.HTTPStatus.SERVICE_UNAVAILABLE] * 3

    def gate(conn, request):
        return conn.respond(answers.pop(0), "loading\n") if answers else None

    def handler(conn):
        conn.send(codec.encode({"name": "fake"}))

    srv = FakeServer(handler, process_request=gate)
    try:
        pol = remote(srv.url, connect_wait=30)
        assert pol.server_metadata == {"name": "fake"} and not answers
        answers.extend([http.HTTPStatus.NOT_FOUND] * 5)
        pol._drop()
        with pytest.raises(BenchError, match="HTTP 404"):  # retrying won't help
            pol.reset(EP)
        assert len(answers) == 4  # one try, not retried
    finally:
        srv.stop()


def scripted_on(port, replies, name="fake"):
    def handler(conn):
        conn.send(codec.encode({"name": name}))
        for reply in replies:
            conn.recv()
            conn.send(reply)

    return FakeServer(handler, port=port)


def test_lost_connection_fails_the_episode_then_reset_reconnects():
    srv = scripted(["close"])
    try:
        pol = remote(srv.url)
        with pytest.raises(EpisodeError, match="lost connection") as e:
            pol.act(env_obs())
        assert e.value.phase == "policy"
    finally:
        srv.stop()
    with pytest.raises(EpisodeError, match="cannot connect"):  # nobody listens: bounded retries
        pol.reset(EP)
    # the server is back on the same port: the next episode's reset reconnects
    srv2 = scripted_on(srv.port, [codec.encode({"actions": np.zeros((5, 7))})])
    try:
        pol.reset(EP)
        assert pol.act(env_obs()).shape == (5, 7)
    finally:
        srv2.stop()


def test_api_key_rejected_is_a_one_line_error(tmp_path, monkeypatch):
    s = ServeProcess("--policy", "random", "--api-key", "k1", log=tmp_path / "serve.log")
    try:
        monkeypatch.setenv("BENCH_API_KEY", "k2")
        with pytest.raises(BenchError, match="HTTP 401"):
            remote(s.url)
        monkeypatch.setenv("BENCH_API_KEY", "k1")
        pol = remote(s.url)
        assert pol.act(env_obs()).shape == (5, 7)
        assert "api_key" not in pol.metadata()["config"]
    finally:
        s.stop()


# --- issue 28: what a server's frames may cost, replies out of step, the key -------------------
def _empty_maps(n: int) -> bytes:
    return b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n  # an array of n empty maps


@pytest.mark.parametrize("where", ["metadata", "reply"])
def test_a_server_frame_of_millions_of_objects_is_refused_at_once(where):
    """A 4 MiB metadata frame of 4M empty maps once cost a client 382 MiB and seconds: past
    codec.SERVER_FRAME's limits it is refused at its header, as a clear error."""
    import time

    import msgpack

    frame = b"\x82" + msgpack.packb("name") + msgpack.packb("fake") + msgpack.packb("pad") + \
        _empty_maps(4 << 20)  # {"name": "fake", "pad": [{}, {}, ...]}

    def handler(conn):
        if where == "metadata":
            conn.send(frame)
            return
        conn.send(codec.encode({"name": "fake"}))
        conn.recv()
        conn.send(frame)

    srv = FakeServer(handler)
    try:
        t = time.monotonic()
        with pytest.raises((BenchError, EpisodeError)) as e:
            remote(srv.url).act(env_obs())
        assert "exceeds max_array_len(65536)" in str(e.value) and time.monotonic() - t < 5
        assert ("malformed metadata" if where == "metadata" else "garbage") in str(e.value)
    finally:
        srv.stop()


def test_a_frame_the_client_did_not_ask_for_is_never_taken_for_a_reply():
    """The server answers each request with its number; after the first reply it sends one
    frame nobody asked for (number 99). The next exchange would have returned 99 (every later
    reply one request off): the episode fails instead, and after the reset's reconnect the
    numbers match again."""
    import threading
    import time

    count = {"conns": 0}

    def handler(conn):
        count["conns"] += 1
        conn.send(codec.encode({"name": "fake"}))
        for n, msg in enumerate(conn, start=1):
            conn.send(codec.encode({"actions": np.full((5, 7), float(n))}))
            if count["conns"] == 1 and n == 1:
                threading.Timer(0.2, conn.send, [codec.encode(
                    {"actions": np.full((5, 7), 99.0)})]).start()

    srv = FakeServer(handler)
    try:
        pol = remote(srv.url)
        assert pol.act(env_obs())[0, 0] == 1
        time.sleep(0.6)
        with pytest.raises(EpisodeError, match="did not ask for .*one was waiting before"):
            pol.act(env_obs())
        pol.reset(EP)
        assert [pol.act(env_obs())[0, 0] for _ in range(3)] == [1, 2, 3]
        assert count["conns"] == 2
    finally:
        srv.stop()


def test_two_frames_for_one_request_are_refused():
    """Every request answered twice, back to back: no exchange returns a frame that is not its
    own reply (the second one is found right after the reply, or before the next request)."""
    seen = []

    def frame(payload: bytes) -> bytes:  # a server's binary frame, written by hand
        n = len(payload)
        return (bytes([0x82, n]) if n < 126 else bytes([0x82, 126]) + n.to_bytes(2, "big")) + \
            payload

    def handler(conn):
        conn.send(codec.encode({"name": "fake"}))
        for msg in conn:
            n = float(codec.decode(msg)["prompt"])
            # both in one write, as a server that answers twice puts them on the wire
            conn.socket.sendall(frame(codec.encode({"actions": np.full((5, 7), n)}))
                                + frame(codec.encode({"actions": np.full((5, 7), -1.0)})))

    srv = FakeServer(handler)
    try:
        pol = remote(srv.url)
        for i in range(6):
            try:
                seen.append(pol.act({**env_obs(), "instruction": str(i)})[0, 0] == i)
            except EpisodeError as e:
                assert "did not ask for" in str(e)
                seen.append("refused")
                pol.reset(EP)
        assert "refused" in seen and False not in seen, seen
    finally:
        srv.stop()


def test_reset_reconnects_when_the_server_closed_an_idle_connection(tmp_path):
    import time

    srv = ServeProcess("--policy", "noop", "--idle-timeout", "0.5", log=tmp_path / "s.log")
    try:
        pol = remote(srv.url)
        assert pol.act(env_obs()).shape == (5, 7)
        time.sleep(1.5)  # the server closed it meanwhile
        pol.reset(EP)
        assert pol.act(env_obs()).shape == (5, 7)
    finally:
        srv.stop()


def test_a_literal_api_key_is_refused_with_where_to_put_it():
    from bench.core.parsing import policy_config
    from policies.remote import RemotePolicy

    for make in (lambda: remote(f"ws://127.0.0.1:{free_port()}", api_key="s3cret"),
                 lambda: policy_config(RemotePolicy, "remote", ["api_key=s3cret"],
                                       {"url": f"ws://127.0.0.1:{free_port()}"})):
        with pytest.raises(BenchError) as e:
            make()
        msg = str(e.value)
        assert "$BENCH_API_KEY" in msg and "api_key_file=PATH" in msg and "manifest" in msg
        assert "s3cret" not in msg


def test_bench_run_refuses_a_literal_key_before_anything_is_written(tmp_path):
    import subprocess

    proc = subprocess.run(
        [sys.executable, "-c", "import sys; from bench.cli import main; sys.exit(main())", "run",
         "--policy", "remote", "--url", f"ws://127.0.0.1:{free_port()}", "--suite",
         "libero_spatial", "--tasks", "0", "--episodes-per-task", "1", "--out",
         str(tmp_path / "run"), "--policy-arg", "api_key=s3cret"],
        cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert len(proc.stderr.strip().splitlines()) == 1 and "$BENCH_API_KEY" in proc.stderr
    assert not (tmp_path / "run").exists()


def test_the_key_comes_from_a_file_and_nothing_of_it_is_recorded(tmp_path, monkeypatch):
    import json

    from bench.core.provenance import policy_identity

    monkeypatch.delenv("BENCH_API_KEY", raising=False)
    keyfile = tmp_path / "key"
    keyfile.write_text("file-key-123\n")
    keyfile.chmod(0o600)
    s = ServeProcess("--policy", "random", "--api-key-file", str(keyfile),
                     log=tmp_path / "serve.log")
    try:
        with pytest.raises(BenchError, match="HTTP 401"):
            remote(s.url)  # no key at all
        pol = remote(s.url, api_key_file=str(keyfile))
        assert pol.act(env_obs()).shape == (5, 7)
        recorded = json.dumps(policy_identity(pol))
        assert "file-key" not in recorded and str(keyfile) not in recorded
        assert "files" not in policy_identity(pol)  # no fingerprint of the key file either
        with pytest.raises(BenchError, match="cannot read the API key from api_key_file"):
            remote(s.url, api_key_file=str(tmp_path / "missing"))
        (tmp_path / "bad").write_text("two words\n")
        with pytest.raises(BenchError, match="one word of printable ASCII"):
            remote(s.url, api_key_file=str(tmp_path / "bad"))
    finally:
        s.stop()


def test_after_a_servers_error_frame_the_next_call_reconnects():
    """openpi's server sends its traceback as a text frame, then closes the connection (1011):
    the client must not spend its next attempt on the dead socket."""
    from websockets.exceptions import ConnectionClosed

    state = {"conns": 0}

    def handler(conn):
        state["conns"] += 1
        conn.send(codec.encode({"name": "openpi-like"}))
        conn.recv()
        if state["conns"] == 1:
            conn.send("Traceback ...\nRuntimeError: boom")
            conn.close(code=1011)
            return
        conn.send(codec.encode({"actions": np.zeros((5, 7))}))
        try:
            conn.recv()
        except ConnectionClosed:
            pass

    srv = FakeServer(handler)
    try:
        pol = remote(srv.url)
        pol.reset(EP)
        with pytest.raises(EpisodeError, match="server error .*RuntimeError: boom"):
            pol.act(env_obs())
        pol.reset(EP)
        assert pol.act(env_obs()).shape == (5, 7) and state["conns"] == 2
        pol.close()
    finally:
        srv.stop()


def test_an_observation_over_the_servers_limit_is_named_as_ours(tmp_path):
    srv = ServeProcess("--policy", "noop", "--max-frame-bytes", "1024", log=tmp_path / "s.log")
    try:
        pol = remote(srv.url)
        with pytest.raises(EpisodeError, match="the observation .* is over .*frame limit"):
            pol.act(env_obs(224))
    finally:
        srv.stop()


def test_a_server_that_stops_reading_cannot_block_a_send_past_the_timeout():
    """A raw peer: completes the websocket handshake, sends its metadata, then never reads, so
    the client's send fills the socket buffers and would block for good."""
    import base64
    import hashlib
    import socket
    import threading
    import time

    lsock = socket.socket()
    lsock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    lsock.bind(("127.0.0.1", 0))
    lsock.listen(1)
    held = []

    def serve():
        conn, _ = lsock.accept()
        held.append(conn)
        req = b""
        while b"\r\n\r\n" not in req:
            req += conn.recv(4096)
        key = [ln.split(b":", 1)[1].strip() for ln in req.split(b"\r\n")
               if ln.lower().startswith(b"sec-websocket-key")][0]
        accept = base64.b64encode(hashlib.sha1(
            key + b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11").digest())
        conn.sendall(b"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\n"
                     b"Connection: Upgrade\r\nSec-WebSocket-Accept: " + accept + b"\r\n\r\n")
        md = codec.encode({"name": "stuck"})
        conn.sendall(bytes([0x82, len(md)]) + md)  # then never read again

    threading.Thread(target=serve, daemon=True).start()
    try:
        pol = remote(f"ws://127.0.0.1:{lsock.getsockname()[1]}", timeout=2, send_size=0)
        t0 = time.monotonic()
        with pytest.raises(EpisodeError, match="lost connection"):
            pol.act(env_obs(1500))  # two 6.75 MB images
        assert time.monotonic() - t0 < 10
    finally:
        for c in held:
            c.close()
        lsock.close()


def test_a_reconnect_that_finds_another_server_stops_instead_of_mixing_rows():
    """The run dir keeps the first connection's metadata frame; a model swapped behind the URL
    while the run reconnects must not answer the rest of its episodes."""
    srv = scripted(["close"])
    try:
        pol = remote(srv.url)
        with pytest.raises(EpisodeError, match="lost connection"):
            pol.act(env_obs())
    finally:
        srv.stop()
    srv2 = scripted_on(srv.port, [codec.encode({"actions": np.zeros((5, 7))})], name="other")
    try:
        with pytest.raises(RunStopped, match="^the server at .* changed") as e:
            pol.reset(EP)
        assert "cannot connect" not in str(e.value)  # refused at once, not retried
        assert pol.metadata()["server"] == {"name": "fake"}
    finally:
        srv2.stop()


def test_a_reconnect_to_the_same_server_with_arrays_in_its_metadata_is_accepted():
    """openpi's metadata frame may hold arrays (norm stats): the same frame again is the same
    server, not a failed connection (== on arrays is ambiguous)."""
    md = {"name": "fake", "norm": {"mean": np.arange(4.0)}}

    def handler(conn):
        conn.send(codec.encode(md))
        conn.recv()
        conn.close()

    srv = FakeServer(handler)
    try:
        pol = remote(srv.url)
        with pytest.raises(EpisodeError, match="lost connection"):
            pol.act(env_obs())
        pol.reset(EP)  # reconnects to the same frame
        assert pol._conn is not None
    finally:
        srv.stop()


def test_a_connections_first_reply_may_take_the_connect_wait_later_ones_the_timeout():
    """openpi compiles on its first call: the first reply of a connection is given
    connect_wait; a later one as slow is a lost connection after ``timeout``."""
    import time

    def handler(conn):
        conn.send(codec.encode({"name": "fake"}))
        for _ in range(2):
            conn.recv()
            time.sleep(2.0)
            conn.send(codec.encode({"actions": np.zeros((5, 7))}))

    srv = FakeServer(handler)
    try:
        pol = remote(srv.url, timeout=1, connect_wait=10)
        assert pol.act(env_obs()).shape == (5, 7)
        with pytest.raises(EpisodeError, match="sent no reply in 1 s"):
            pol.act(env_obs())
    finally:
        srv.stop()


def test_a_stuck_server_costs_its_timeouts_once_then_the_run_stops():
    """A server that takes connections and never replies: the first exchange gets the connect
    wait (it may be compiling), reconnects to it get the per-reply timeout (a reconnect to a
    server that replied before, or sat out that wait, is not compiling), and the third
    exchange in a row with no reply stops the run (RunStopped), rather than every later
    episode waiting out its timeouts."""
    import threading
    import time

    done = threading.Event()

    def handler(conn):
        conn.send(codec.encode({"name": "fake"}))
        conn.recv()
        done.wait(30)

    srv = FakeServer(handler)
    try:
        pol = remote(srv.url, timeout=0.5, connect_wait=2)
        waits = []
        for _ in range(2):
            t = time.monotonic()
            with pytest.raises(EpisodeError, match="sent no reply in"):
                pol.act(env_obs())
            waits.append(time.monotonic() - t)
            pol.reset(EP)
        assert 1.9 < waits[0] < 4 and waits[1] < 1.5, waits
        with pytest.raises(RunStopped, match="has not answered 3 times in a row"):
            pol.act(env_obs())
    finally:
        done.set()
        srv.stop()


def test_a_reply_resets_the_count_of_silent_exchanges():
    """Requests 1, 2, 4, 5 go unanswered (the connection is dropped after a second), 3 and 6
    are answered: never three silent in a row, so the run goes on."""
    import time

    n = [0]

    def handler(conn):
        conn.send(codec.encode({"name": "fake"}))
        while True:
            conn.recv()
            n[0] += 1
            if n[0] % 3:
                time.sleep(1.0)
                return
            conn.send(codec.encode({"actions": np.zeros((5, 7))}))

    srv = FakeServer(handler)
    try:
        pol = remote(srv.url, timeout=0.3, connect_wait=0)
        for _ in range(2):
            for _ in range(2):
                with pytest.raises(EpisodeError, match="sent no reply"):
                    pol.act(env_obs())
                pol.reset(EP)
            assert pol.act(env_obs()).shape == (5, 7)
        assert n[0] == 6
    finally:
        srv.stop()


@pytest.mark.parametrize("shape", [(256, 256, 3), (180, 320, 3), (97, 51, 3)])
def test_resize_with_pad_is_openpis_on_real_pixels(shape):
    from openpi_client import image_tools

    from policies.remote import resize_with_pad

    img = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
    np.testing.assert_array_equal(resize_with_pad(img, 224),
                                  image_tools.resize_with_pad(img, 224, 224))


def test_a_wait_that_ran_out_is_not_repeated_until_a_connect_succeeds(capsys):
    """A server gone for good mid-run: the first reset waits connect_wait, later resets (one per
    episode left) fail after their tries, not after another wait each."""
    import time

    port = free_port()
    srv = scripted_on(port, [])  # metadata, then it closes
    pol = remote(srv.url, connect_wait=2.0)
    with pytest.raises(EpisodeError, match="lost connection"):
        pol.act(env_obs())
    srv.stop()
    t0 = time.monotonic()
    with pytest.raises(EpisodeError, match="cannot connect"):
        pol.reset(EP)
    first = time.monotonic() - t0
    t0 = time.monotonic()
    with pytest.raises(EpisodeError, match="cannot connect"):
        pol.reset(EP)
    assert first >= 1.0 and time.monotonic() - t0 < 0.8  # waited ~2 s; then two quick tries
    assert capsys.readouterr().err.count("is not up yet") == 1
    srv = scripted_on(port, [])  # back: connects, and a later outage is waited for again
    try:
        pol.reset(EP)
        assert pol._conn is not None and not pol._gave_up
    finally:
        srv.stop()


def test_metadata_frames_in_another_key_order_are_the_same_server():
    from policies.remote import _frame_bytes

    assert _frame_bytes({"a": 1, "b": {"x": np.zeros(2), "y": [1, {"q": 1, "p": 2}]}}) == \
        _frame_bytes({"b": {"y": [1, {"p": 2, "q": 1}], "x": np.zeros(2)}, "a": 1})
    assert _frame_bytes({"a": 1}) != _frame_bytes({"a": 2})


def test_a_server_that_never_completes_the_handshake_is_one_timeout_not_five():
    """A port that accepts TCP and never answers the websocket handshake (a server whose event
    loop is blocked): one open timeout, then a clear error, not retries * timeout."""
    import socket
    import time

    with socket.socket() as lsock:
        lsock.bind(("127.0.0.1", 0))
        lsock.listen(8)
        t = time.monotonic()
        with pytest.raises(BenchError, match="did not complete a connection in 0.5 s"):
            remote(f"ws://127.0.0.1:{lsock.getsockname()[1]}", timeout=0.5, retries=4)
        assert time.monotonic() - t < 2
