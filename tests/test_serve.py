"""bench serve: openpi-client interop over a real socket, security, health check, batching."""

from __future__ import annotations

import asyncio
import pickle
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from policies import codec  # noqa: E402
from policies.base import Policy  # noqa: E402
from policies.serve import Batcher, PolicyServer, wire_to_obs  # noqa: E402
from tests.standins.serving import ServeProcess  # noqa: E402

import openpi_client.websocket_client_policy as wcp
# openpi-client 0.1.2 calls websockets' connect() the pre-17 way; that warning is theirs.
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")
KEY = "s3cret-key"


def libero_obs(size=224):
    return {"observation/image": np.zeros((size, size, 3), np.uint8),
            "observation/wrist_image": np.full((size, size, 3), 9, np.uint8),
            "observation/state": np.linspace(-0.5, 0.5, 8), "prompt": "pick up the bowl"}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = ServeProcess("--policy", "random", "--api-key", KEY,
                     log=tmp_path_factory.mktemp("serve") / "serve.log")
    yield s
    s.stop()


@pytest.fixture(scope="module")
def small_server(tmp_path_factory):
    s = ServeProcess("--policy", "noop", "--max-frame-bytes", "4096",
                     log=tmp_path_factory.mktemp("serve") / "serve.log")
    yield s
    s.stop()


def test_openpi_client_talks_to_bench_serve(server):
    assert server.host == "127.0.0.1"  # loopback unless told otherwise
    client = wcp.WebsocketClientPolicy("127.0.0.1", server.port, api_key=KEY)
    md = client.get_server_metadata()
    assert md["name"] == "random" and md["server"] == "bench serve"
    r1 = client.infer(libero_obs())
    r2 = client.infer(libero_obs())
    assert r1["actions"].shape == (5, 7) and r1["actions"].dtype == np.float64
    assert np.abs(r1["actions"]).max() <= 1.0
    assert "infer_ms" in r1["server_timing"] and "prev_total_ms" in r2["server_timing"]
    with pytest.raises(RuntimeError, match="missing observation/image"):
        client.infer({"observation/state": np.zeros(8), "prompt": "x"})
    r3 = client.infer(libero_obs())  # still usable after an error frame
    assert r3["actions"].shape == (5, 7)


def test_the_metadata_frame_fingerprints_what_the_server_loaded(tmp_path):
    """A client's run dir keeps this frame: a checkpoint retrained at the same path, or another
    --seed, must change it."""
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"v1" * 5000)
    md1 = PolicyServer(Policy(checkpoint=str(ckpt)), seed=7).metadata
    ckpt.write_bytes(b"v2" * 5000)
    md2 = PolicyServer(Policy(checkpoint=str(ckpt)), seed=7).metadata
    md3 = PolicyServer(Policy(checkpoint=str(ckpt)), seed=8).metadata
    assert md1["files"]["checkpoint"]["size"] == 10000 and md1["seed"] == 7
    assert md1["files"] != md2["files"] and md2 != md3 and md1["server"] == "bench serve"


def test_api_key_is_required(server):
    from websockets.exceptions import InvalidStatus

    for key in (None, "wrong", KEY + "x"):
        with pytest.raises(InvalidStatus) as e:
            wcp.WebsocketClientPolicy("127.0.0.1", server.port, api_key=key)
        assert e.value.response.status_code == 401


def test_healthz_answers_200_without_key(server):
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=10) as r:
        assert r.status == 200 and r.read() == b"OK\n"


def _raw(server, key=None):
    from policies.remote import ws_connect

    conn = ws_connect(server.url, max_size=None,
                      additional_headers={"Authorization": f"Api-Key {key}"} if key else None)
    assert isinstance(codec.decode(conn.recv(timeout=10)), dict)  # metadata frame first
    return conn


def test_malformed_frames_get_error_frames(server, tmp_path):
    marker = tmp_path / "unpickled"

    class Boom:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    conn = _raw(server, KEY)
    for frame, match in [(b"\xc1\xc1", "malformed"), ("a text frame", "text frame"),
                         (pickle.dumps(Boom()), "malformed"), (codec.encode([1, 2]), "map"),
                         (codec.encode({**libero_obs(), "observation/state": np.zeros(3)}),
                          "8 finite"),
                         (codec.encode({**libero_obs(), "observation/image": np.zeros((4, 4))}),
                          "uint8")]:
        conn.send(frame)
        reply = conn.recv(timeout=10)
        assert isinstance(reply, str) and match in reply, reply
    assert not marker.exists()
    conn.send(codec.encode(libero_obs()))
    assert codec.decode(conn.recv(timeout=10))["actions"].shape == (5, 7)
    conn.close()


def test_oversized_frames(small_server):
    from websockets.exceptions import ConnectionClosed

    conn = _raw(small_server)
    conn.send(codec.encode({"observation/state": np.zeros(8), "pad": b"x" * 5000}))
    reply = conn.recv(timeout=10)
    assert isinstance(reply, str) and "exceeds the limit of 4096" in reply
    conn.send(codec.encode({"observation/state": np.zeros(8), "prompt": "x"}))
    assert codec.decode(conn.recv(timeout=10))["actions"].shape == (5, 7)  # noop, no images
    conn.send(b"x" * 20000)  # over twice the limit: websockets cuts the connection (1009)
    with pytest.raises(ConnectionClosed) as e:
        conn.recv(timeout=10)
    assert e.value.rcvd is not None and e.value.rcvd.code == 1009


def test_wire_to_obs_maps_openpi_state_to_the_policy_contract():
    obs = wire_to_obs({**libero_obs(8), "observation/state": np.array(
        [0.1, 0.2, 0.3, 0, 0, np.pi / 2, 0.04, -0.04])})
    np.testing.assert_allclose(obs["eef_quat"], [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
    assert obs["instruction"] == "pick up the bowl" and obs["wrist_image"][0, 0, 0] == 9
    chw = wire_to_obs({**libero_obs(8), "observation/image": np.zeros((3, 8, 8), np.uint8)})
    assert chw["agentview_image"].shape == (8, 8, 3)


# --- batching (in-process server, real sockets) -------------------------------------------------
class BatchedFake(Policy):
    name = "batched_fake"
    batched = True
    needs_images = False

    def __init__(self):
        super().__init__()
        self.batch_sizes: list[int] = []

    def act(self, obs):
        return self.act_batch([obs])[0]

    def act_batch(self, observations):
        self.batch_sizes.append(len(observations))
        time.sleep(0.05)
        return [np.full((4, 7), float(o["eef_pos"][0])) for o in observations]


def _serve_in_thread(policy, **kw):
    ready = threading.Event()
    box = {}

    def run():
        server = PolicyServer(policy, "127.0.0.1", 0, **kw)
        box["server"] = server
        asyncio.run(server.serve_forever(ready=lambda p: (box.update(port=p), ready.set())))

    threading.Thread(target=run, daemon=True).start()
    assert ready.wait(20)
    return box["port"]


def test_concurrent_requests_are_batched_for_batched_policies():
    pol = BatchedFake()
    port = _serve_in_thread(pol, max_batch=4, max_wait_ms=300)
    clients = [wcp.WebsocketClientPolicy("127.0.0.1", port) for _ in range(4)]
    out = [None] * 4

    def ask(i):
        out[i] = clients[i].infer({"eef_pos": np.array([float(i), 0, 0]), "prompt": "x"})

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    for i, r in enumerate(out):
        assert r is not None and (r["actions"] == i).all()  # each client gets its own answer
    assert max(pol.batch_sizes) > 1 and sum(pol.batch_sizes) == 4
    assert max(r["server_timing"]["batch_size"] for r in out) > 1


def test_unbatched_policies_answer_one_at_a_time():
    class One(BatchedFake):
        batched = False

    b = Batcher(One(), max_batch=8, max_wait_ms=50)
    assert not b.batched

    async def go():
        return await asyncio.gather(*[b.submit({"eef_pos": np.array([1.0])}) for _ in range(3)])

    results = asyncio.run(go())
    assert [n for _, _, n in results] == [1, 1, 1]
    b.close()


def test_serve_cli_defaults_to_loopback():
    import argparse

    from policies.serve import add_arguments, register_cli

    p = argparse.ArgumentParser()
    add_arguments(p)
    a = p.parse_args(["--policy", "random"])
    assert a.host == "127.0.0.1" and a.port == 8000 and a.max_batch >= 1
    sub = argparse.ArgumentParser().add_subparsers(dest="cmd")
    commands = {}
    register_cli(sub, commands)
    assert callable(commands["serve"])


def test_unknown_policy_is_a_one_line_error(tmp_path):
    import subprocess

    proc = subprocess.run([sys.executable, "-m", "policies.serve", "--policy", "nope"],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.startswith("error: Unknown policy 'nope'")


def test_healthz_and_no_key_needed_by_default(small_server):
    try:
        urllib.request.urlopen(f"http://127.0.0.1:{small_server.port}/healthz", timeout=10)
    except urllib.error.URLError as e:  # pragma: no cover
        pytest.fail(str(e))


def test_policies_get_writable_images_and_chunks_are_checked():
    class Picky(Policy):
        name = "picky"

        def __init__(self, shape):
            super().__init__()
            self.shape = shape

        def act(self, obs):
            obs["agentview_image"][0, 0] = 1  # a local policy may write into its input
            obs["eef_pos"][0] = obs["gripper_qpos"][0] = 0.0  # the state too
            return np.zeros(self.shape)

    port = _serve_in_thread(Picky((7,)))
    client = wcp.WebsocketClientPolicy("127.0.0.1", port)
    assert client.infer(libero_obs(32))["actions"].shape == (1, 7)  # one action: [1, 7]
    port = _serve_in_thread(Picky((3, 6)))
    client = wcp.WebsocketClientPolicy("127.0.0.1", port)
    with pytest.raises(RuntimeError, match=r"actions of shape \[3, 6\], expected \[H, 7\]"):
        client.infer(libero_obs(32))


def test_a_relayed_remotes_run_stop_reaches_the_client_as_an_error_frame():
    """A served `remote` whose own server was swapped raises RunStopped (a BaseException):
    its client gets the reason as openpi's error frame, not a bare close."""
    from bench.core.errors import RunStopped

    class Relay(Policy):
        name = "relay"

        def act(self, obs):
            raise RunStopped("the server at ws://x changed")

    client = wcp.WebsocketClientPolicy("127.0.0.1", _serve_in_thread(Relay()))
    with pytest.raises(RuntimeError, match="RunStopped: the server at ws://x changed"):
        client.infer(libero_obs(32))


def test_a_served_wam_samples_with_its_protocols_seed(tmp_path):
    """The wire carries no episode: bench serve resets the policy once, with the protocol's
    seed (fastwam: 42), which a WAM's fixed_per_call noise then uses for every call."""
    import json

    from tests.test_wam_frontend import DREAM_STATS, FACTORY

    stats = tmp_path / "stats.json"
    stats.write_text(json.dumps(DREAM_STATS))
    log = tmp_path / "calls.jsonl"
    srv = ServeProcess("--policy", "dreamwam", "--policy-arg",
                       f"model_factory={FACTORY},device=cpu", "--stats", str(stats),
                       log=tmp_path / "serve.log", env={"WAM_STANDIN_LOG": str(log)})
    try:
        client = wcp.WebsocketClientPolicy("127.0.0.1", srv.port)
        client.infer(libero_obs(64))
    finally:
        srv.stop()
    calls = [json.loads(x) for x in log.read_text().splitlines()]
    assert [c["seed"] for c in calls if c["event"] == "call"] == [42]
