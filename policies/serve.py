"""``bench serve``: any registered policy behind the openpi websocket protocol.

Per connection: one metadata frame (the policy's metadata), then each binary frame is an
observation (openpi's LIBERO keys or our own) answered by ``{"actions", "server_timing"}``.

Non-obvious behaviours:
- Binds 127.0.0.1 unless ``--host`` says otherwise. With ``--api-key`` (or ``$BENCH_API_KEY``) the
  handshake needs ``Authorization: Api-Key <key>`` (compared in constant time), else HTTP 401.
  ``GET /healthz`` answers 200 ``OK`` without a key.
- Frames are decoded by ``policies.codec`` only: nothing is unpickled or evaluated. A malformed
  frame, a text frame, or one over ``--max-frame-bytes`` gets a text error frame and the connection
  stays usable; a frame over twice that limit is cut off by websockets (close code 1009).
- Requests from all connections go to one inference thread. For ``batched = True`` policies it
  gathers up to ``--max-batch`` requests, waiting at most ``--max-wait-ms`` after the first, and
  calls ``act_batch`` once; other policies answer one request at a time.
- An 8-D ``observation/state`` becomes eef_pos / eef_quat (xyzw, from the axis-angle) /
  gripper_qpos; ``joint_pos`` is zeros unless sent. There is no reset message on the wire: the
  policy's ``reset`` is called once at start-up.
"""

from __future__ import annotations

import argparse
import asyncio
import hmac
import http
import json
import os
import queue
import sys
import threading
import time
import traceback

import numpy as np

from bench.core.errors import BenchError, RunStopped
from policies import codec
from policies.base import EpisodeInfo
from policies.wam import axisangle2quat

IMAGE_KEYS = {"agentview_image": ("agentview_image", "observation/image"),
              "wrist_image": ("wrist_image", "observation/wrist_image")}


def _image(a, key: str) -> np.ndarray:
    if isinstance(a, np.ndarray) and a.ndim == 3 and a.shape[0] == 3 and a.shape[2] != 3:
        a = a.transpose(1, 2, 0)  # CHW, as openpi's LiberoInputs accepts
    if not (isinstance(a, np.ndarray) and a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3):
        got = f"{a.dtype} {list(a.shape)}" if isinstance(a, np.ndarray) else type(a).__name__
        raise ValueError(f"{key} must be uint8 [H, W, 3], got {got}")
    return np.array(a)  # writable, as a local policy's images are (decoded ones are views)


def wire_to_obs(msg, need_images: bool = True) -> dict:
    """An observation frame (openpi LIBERO keys or the Policy contract's) -> Policy observation."""
    if not isinstance(msg, dict):
        raise ValueError(f"observation must be a map, got {type(msg).__name__}")
    obs = {}
    for ours, keys in IMAGE_KEYS.items():
        key = next((k for k in keys if k in msg), None)
        if key is not None:
            obs[ours] = _image(msg[key], key)
        elif need_images:
            raise ValueError(f"missing {keys[1]} (or {keys[0]})")
    state = msg.get("observation/state", msg.get("state"))
    if state is not None:
        s = np.array(state, dtype=np.float64).reshape(-1)  # writable, not a view of the frame
        if s.shape != (8,) or not np.isfinite(s).all():
            raise ValueError(f"observation/state must be 8 finite numbers, got {list(s.shape)}")
        obs.update(eef_pos=s[:3], eef_quat=axisangle2quat(s[3:6]), gripper_qpos=s[6:8])
    for k in ("eef_pos", "eef_quat", "gripper_qpos", "joint_pos"):
        if k in msg:
            obs[k] = np.array(msg[k], dtype=np.float64)
    obs.setdefault("joint_pos", np.zeros(7))
    prompt = msg.get("prompt", msg.get("instruction", ""))
    if not isinstance(prompt, str):
        raise ValueError(f"prompt must be a string, got {type(prompt).__name__}")
    obs["instruction"] = prompt
    return obs


class Batcher:
    """One inference thread; gathers concurrent requests into ``act_batch`` calls."""

    def __init__(self, policy, max_batch: int = 8, max_wait_ms: float = 5.0):
        self.policy, self.max_batch, self.max_wait = policy, max(1, max_batch), max_wait_ms / 1e3
        self.batched = bool(getattr(policy, "batched", False))
        self.q: queue.Queue = queue.Queue()
        self.thread = threading.Thread(target=self._run, name="inference", daemon=True)
        self.thread.start()

    def submit(self, obs) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self.q.put((obs, fut, loop))
        return fut

    def _gather(self, first) -> list:
        batch = [first]
        deadline = time.monotonic() + self.max_wait
        while self.batched and len(batch) < self.max_batch:
            try:
                item = self.q.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            if item is None:
                self.q.put(None)
                break
            batch.append(item)
        return batch

    def _infer(self, obs: list) -> list:
        if self.batched:
            try:
                outs = list(self.policy.act_batch(obs))
                if len(outs) != len(obs):
                    raise RuntimeError(f"act_batch returned {len(outs)} chunks for {len(obs)}")
                return outs
            except (Exception, RunStopped) as e:  # a relayed remote's server swapped too
                return [e] * len(obs)
        outs = []
        for o in obs:
            try:
                outs.append(self.policy.act(o))
            except (Exception, RunStopped) as e:
                outs.append(e)
        return outs

    def _run(self) -> None:
        while (first := self.q.get()) is not None:
            batch = self._gather(first)
            t0 = time.perf_counter()
            outs = self._infer([b[0] for b in batch])
            ms = (time.perf_counter() - t0) * 1e3
            for (_, fut, loop), out in zip(batch, outs):
                loop.call_soon_threadsafe(_settle, fut, out, ms, len(batch))

    def close(self) -> None:
        self.q.put(None)


def _settle(fut: asyncio.Future, out, ms: float, n: int) -> None:
    if fut.cancelled():
        return
    if isinstance(out, BaseException):
        fut.set_exception(out)
    else:
        fut.set_result((out, ms, n))


class PolicyServer:
    def __init__(self, policy, host: str = "127.0.0.1", port: int = 8000,
                 api_key: str | None = None, max_batch: int = 8, max_wait_ms: float = 5.0,
                 max_frame_bytes: int = 16 << 20, seed: int | None = None):
        self.policy, self.host, self.port = policy, host, int(port)
        self.api_key = api_key or None
        self.max_frame = int(max_frame_bytes)
        self.need_images = bool(getattr(policy, "needs_images", True))
        self.batcher = Batcher(policy, max_batch, max_wait_ms)
        from bench.core.provenance import policy_identity

        # the policy's metadata with a fingerprint of every file it loaded, and its seed: a
        # client's run dir keeps this frame, so a retrained checkpoint served at the same path,
        # or another --seed, is another identity
        md = dict(policy_identity(policy), server="bench serve", wire="openpi-msgpack-numpy")
        if seed is not None:
            md["seed"] = seed
        self.metadata = json.loads(json.dumps(md, default=str))

    def _process_request(self, connection, request):
        if request.path.split("?")[0] == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key:
            got = (request.headers.get("Authorization") or "").encode()
            if not hmac.compare_digest(got, f"Api-Key {self.api_key}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "Unauthorized\n")
        return None

    async def _reply(self, msg) -> bytes | str:
        if isinstance(msg, str):
            return "error: expected a binary msgpack frame, got a text frame"
        if len(msg) > self.max_frame:
            return f"error: frame of {len(msg)} bytes exceeds the limit of {self.max_frame}"
        try:
            obs = wire_to_obs(codec.decode(msg), self.need_images)
        except (codec.DecodeError, ValueError, TypeError, KeyError) as e:
            return f"error: malformed observation: {e}"
        try:
            actions, ms, n = await self.batcher.submit(obs)
            actions = np.asarray(actions, dtype=np.float64)
        except (Exception, RunStopped):  # a relayed remote's RunStopped reaches its client too
            return "error in policy inference:\n" + traceback.format_exc(limit=5)
        if actions.ndim == 1 and actions.shape[0] == 7:
            actions = actions[None]
        if actions.ndim != 2 or actions.shape[1] != 7 or actions.shape[0] < 1:
            return f"error in policy inference: actions of shape {list(actions.shape)}, expected [H, 7]"
        return {"actions": actions, "server_timing": {"infer_ms": ms, "batch_size": n}}

    async def _handler(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            await ws.send(codec.encode(self.metadata))
            prev_total = None
            async for msg in ws:
                t0 = time.perf_counter()
                reply = await self._reply(msg)
                if isinstance(reply, dict):
                    if prev_total is not None:
                        reply["server_timing"]["prev_total_ms"] = prev_total
                    reply = codec.encode(reply)
                await ws.send(reply)
                prev_total = (time.perf_counter() - t0) * 1e3
        except ConnectionClosed:
            pass

    async def serve_forever(self, ready=None) -> None:
        from websockets.asyncio.server import serve

        async with serve(self._handler, self.host, self.port, compression=None,
                         max_size=2 * self.max_frame, process_request=self._process_request,
                         ping_interval=None) as server:
            port = server.sockets[0].getsockname()[1]
            print(f"bench serve: {self.policy.name} on ws://{self.host}:{port} "
                  f"(health: http://{self.host}:{port}/healthz)", file=sys.stderr, flush=True)
            if ready:
                ready(port)
            await asyncio.Future()


# --- command line -------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", required=True, help="any registered policy (bench list --policies)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    p.add_argument("--port", type=int, default=8000, help="0 picks a free port")
    p.add_argument("--api-key",
                   help="require 'Authorization: Api-Key KEY' (default $BENCH_API_KEY)")
    p.add_argument("--policy-arg", action="append", default=[], metavar="K=V")
    for flag in ("--checkpoint", "--stats", "--device", "--dtype"):
        p.add_argument(flag, help="passed to the policy")
    p.add_argument("--max-batch", type=int, default=8, help="requests per act_batch call")
    p.add_argument("--max-wait-ms", type=float, default=5.0, help="wait for a batch to fill")
    p.add_argument("--max-frame-bytes", type=int, default=16 << 20)
    p.add_argument("--seed", type=int, help="the run seed the policy is reset with, e.g. for a "
                   "WAM's noise (default: its protocol's, fastwam 42, openpi 7)")


def cmd_serve(a) -> int:
    from bench.core.parsing import policy_config
    from policies import make_policy, policy_class

    if a.max_batch < 1 or not 0 <= a.max_wait_ms < float("inf") or a.max_frame_bytes < 1024:
        raise BenchError("--max-batch must be >= 1, --max-wait-ms >= 0, --max-frame-bytes >= 1024")
    if not 0 <= a.port <= 65535:
        raise BenchError(f"--port must be in 0..65535, got {a.port}")
    if a.seed is not None and not 0 <= a.seed < 2 ** 32:  # what numpy's and MuJoCo's seeding take
        raise BenchError(f"--seed must be in 0..{2 ** 32 - 1}, got {a.seed}")
    config = policy_config(policy_class(a.policy), a.policy, a.policy_arg,
                           {f: getattr(a, f) for f in ("checkpoint", "stats", "device", "dtype")})
    api_key = a.api_key or os.environ.get("BENCH_API_KEY")
    if a.host not in ("127.0.0.1", "localhost", "::1") and not api_key:
        print(f"warning: serving on {a.host} without an API key", file=sys.stderr)
    policy = make_policy(a.policy, config)
    from bench.core.vocab import get_protocol

    seed = a.seed if a.seed is not None else get_protocol(policy.protocol).seed
    policy.reset(EpisodeInfo("serve", "", 0, "", seed, 0))  # one stream for the server's life
    server = PolicyServer(policy, a.host, a.port, api_key, a.max_batch, a.max_wait_ms,
                          a.max_frame_bytes, seed)
    try:
        asyncio.run(server.serve_forever())
    except KeyboardInterrupt:
        pass
    except OSError as e:  # the port in use, a host that does not resolve or is not this machine's
        raise BenchError(f"cannot listen on {a.host}:{a.port} ({e.strerror or e}); pick a free "
                         "--port (0: any) or a --host of this machine") from None
    finally:
        server.batcher.close()
        policy.close()
    return 0


def register_cli(subparsers, commands: dict) -> None:
    """Add ``bench serve`` to bench/cli.py's subparsers and its command table."""
    p = subparsers.add_parser("serve", help="serve a policy over the openpi websocket protocol")
    add_arguments(p)
    commands["serve"] = cmd_serve


def main(argv=None) -> int:
    from bench.core.parsing import Parser

    p = Parser(prog="bench serve", description=__doc__.split("\n")[0])
    add_arguments(p)
    a = p.parse_args(argv)
    try:
        return cmd_serve(a)
    except BenchError as e:
        print(f"error: {e}", file=sys.stderr)
        return e.exit_code


if __name__ == "__main__":
    sys.exit(main())
