"""``bench serve``: any registered policy behind the openpi websocket protocol.

Per connection: one metadata frame (the policy's metadata), then each binary frame is an
observation (openpi's LIBERO keys or our own) answered by ``{"actions", "server_timing"}``.

Non-obvious behaviours:
- Binds 127.0.0.1 unless ``--host`` says otherwise; any other address (``""`` is every
  interface) needs a key or ``--allow-unauthenticated``. With a key (``--api-key-file``,
  ``$BENCH_API_KEY`` or ``--api-key``) the handshake needs one ``Authorization: Api-Key <key>``
  header (compared in constant time), else HTTP 401 (two of them: 400). ``GET /healthz``
  answers 200 ``OK`` without a key.
- Frames are decoded by ``policies.codec`` only, within ``codec.OBSERVATION``'s element limits
  and off the event loop (a frame over ``INLINE_DECODE_BYTES`` goes to a small thread pool), so
  one client's frame cannot stall the others. A malformed frame, a text frame, or one over
  ``--max-frame-bytes`` gets a one-line text error frame and the connection stays usable; a frame
  over twice that limit is cut off by websockets (close code 1009).
- Bounded per connection: one frame queued behind the one in hand (websockets' ``max_queue``),
  ``--idle-timeout`` s without a frame (or with a reply the client does not read) closes it,
  keepalive pings (every ``--ping-interval`` s, jittered) find a dead peer. At most
  ``--max-connections`` are open; one more is answered HTTP 503 with the reason. Frames over
  1 MiB are read by one connection at a time, in turns (``LargeFrameGate``), so a few huge
  frames cannot hold the event loop together. See docs/security.md.
- Requests from all connections go to one inference thread. For ``batched = True`` policies it
  gathers up to ``--max-batch`` requests, waiting at most ``--max-wait-ms`` after the first, and
  calls ``act_batch`` once; other policies answer one request at a time. Each request is checked
  before it joins a batch, and a batch that raises is rerun one request at a time, so one bad
  request fails only its own client.
- A policy error reaches the client as one line (``error in policy inference: Type: message``);
  its traceback goes to the server's stderr (the first few in full, then a count).
- An 8-D ``observation/state`` becomes eef_pos / eef_quat (xyzw, from the axis-angle) /
  gripper_qpos; ``joint_pos`` is zeros unless sent. There is no reset message on the wire: the
  policy's ``reset`` is called once at start-up.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import hmac
import http
import ipaddress
import itertools
import json
import math
import os
import queue
import random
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
#: the Policy contract's vectors and their lengths (bench.env)
VECTORS = {"eef_pos": 3, "eef_quat": 4, "gripper_qpos": 2, "joint_pos": 7}
#: --max-frame-bytes range: an observation of two 1024x1024 images is ~6 MiB
MIN_FRAME_BYTES, MAX_FRAME_BYTES = 1024, 256 << 20
#: --max-connections range, and the TCP connections allowed beyond it that have not finished
#: their handshake yet (websockets closes those after OPEN_TIMEOUT s)
MAX_CONNECTIONS, HANDSHAKE_SLACK, OPEN_TIMEOUT = 65_536, 64, 10.0
#: file descriptors the process needs besides its connections (the policy's files, threads)
FD_RESERVE = 64
#: frames up to this size are decoded on the event loop: codec.OBSERVATION's 4,096 elements
#: and 1 MiB of copies bound that to ~3 ms (the worst, ~400 tiny arrays; an observation of two
#: 224x224 images: 0.06 ms), less than the thread hand-offs would cost; larger ones go to the
#: decode thread pool
INLINE_DECODE_BYTES = 1 << 20
#: policy errors logged with their traceback; later ones are counted, one line every 10 s
TRACEBACKS_LOGGED = 10
#: a frame part-way in with this much buffered is large (an observation is ~300 KB): only
#: LARGE_FRAME_SLOTS connections at a time read one, each for LARGE_FRAME_SLICE_S while others
#: wait (see LargeFrameGate)
LARGE_FRAME_BYTES, LARGE_FRAME_SLOTS, LARGE_FRAME_SLICE_S = 1 << 20, 1, 0.25


def _clip(text: str, limit: int = 300) -> str:
    line = text.splitlines()[0] if text else ""
    return line if len(line) <= limit else line[:limit - 3] + "..."


def one_line(e: BaseException) -> str:
    """An exception as one line for a client: its type and the first line of its message."""
    msg = str(e).strip()
    return f"{type(e).__name__}: {_clip(msg)}" if msg else type(e).__name__


def is_loopback(host: str) -> bool:
    """Whether a --host value binds this machine's loopback only ("" binds every interface, a
    name other than localhost may resolve to anything)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind(host: str, api_key: str | None, allow_unauthenticated: bool) -> None:
    """Refuse to serve beyond loopback without a key unless told to (BenchError)."""
    if is_loopback(host) or api_key or allow_unauthenticated:
        return
    where = "every interface" if host in ("", "0.0.0.0", "::") else repr(host)
    raise BenchError(f"--host {host!r} serves on {where}, where other machines can reach the "
                     "policy, and no API key is set: give one (--api-key-file PATH or "
                     "$BENCH_API_KEY), or pass --allow-unauthenticated on a network you trust")


def _image(a, key: str) -> np.ndarray:
    if isinstance(a, np.ndarray) and a.ndim == 3 and a.shape[0] == 3 and a.shape[2] != 3:
        a = a.transpose(1, 2, 0)  # CHW, as openpi's LiberoInputs accepts
    if not (isinstance(a, np.ndarray) and a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3
            and a.shape[0] > 0 and a.shape[1] > 0):
        got = f"{a.dtype} {list(a.shape)}" if isinstance(a, np.ndarray) else type(a).__name__
        raise ValueError(f"{key} must be uint8 [H, W, 3], got {got}")
    return np.array(a)  # writable, as a local policy's images are (decoded ones are views)


def _vector(v, key: str, n: int) -> np.ndarray:
    try:
        a = np.array(v, dtype=np.float64)  # writable, not a view of the frame
    except (TypeError, ValueError):
        raise ValueError(f"{key} must be {n} finite numbers, got {type(v).__name__}") from None
    if a.shape != (n,) or not np.isfinite(a).all():
        what = list(a.shape) if a.shape != (n,) else "non-finite values"
        raise ValueError(f"{key} must be {n} finite numbers, got {what}")
    return a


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
        try:
            s = np.array(state, dtype=np.float64).reshape(-1)  # writable, not a frame's view
        except (TypeError, ValueError):
            s = np.zeros(0)
        if s.shape != (8,) or not np.isfinite(s).all():
            raise ValueError(f"observation/state must be 8 finite numbers, got {list(s.shape)}")
        obs.update(eef_pos=s[:3], eef_quat=axisangle2quat(s[3:6]), gripper_qpos=s[6:8])
    for k, n in VECTORS.items():
        if k in msg:
            obs[k] = _vector(msg[k], k, n)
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
            except RunStopped as e:  # a relayed remote's server swapped: every request fails
                return [e] * len(obs)
            except Exception as e:
                if len(obs) == 1:
                    return [e]
                # one request may have sunk the batch: each alone, so it fails only its own
                return [self._infer([o])[0] for o in obs]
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


class LargeFrameGate:
    """Connections that are part-way through a large frame take turns to read it.

    websockets assembles a frame on the event loop: the last chunk of a 16 MiB frame costs the
    loop a copy and an unmasking of 16 MiB (~10-30 ms), in one callback, and several such
    frames completing in one loop iteration would hold every other client for the sum. Here at
    most ``slots`` connections read a large frame at once; the others stop reading (the kernel
    holds their bytes, and their senders block) until one finishes its frame or its time slice
    runs out, round robin, so a trickling sender cannot keep the slot. Frames below
    ``threshold`` (every observation) never wait. Bytes buffered per connection are websockets'
    ``protocol.reader.buffer``."""

    def __init__(self, slots: int = LARGE_FRAME_SLOTS, threshold: int = LARGE_FRAME_BYTES,
                 slice_s: float = LARGE_FRAME_SLICE_S):
        import collections

        self.slots, self.threshold, self.slice_s = slots, threshold, slice_s
        self.holders: dict = {}  # connection -> the grant's number (a later timer ignores it)
        self.waiting: collections.deque = collections.deque()
        self._grants = itertools.count()

    @staticmethod
    def _buffered(conn) -> int:
        reader = getattr(getattr(conn, "protocol", None), "reader", None)
        return len(getattr(reader, "buffer", b""))

    def after_data(self, conn) -> None:
        """After websockets parsed what arrived: take, keep, give back or wait for a slot."""
        large = self._buffered(conn) >= self.threshold
        if conn in self.holders:
            if not large:  # its frame is in
                del self.holders[conn]
                self._grant()
        elif large:
            if len(self.holders) < self.slots and not self.waiting:
                self._take(conn)
            else:
                conn.transport.pause_reading()
                if conn not in self.waiting:
                    self.waiting.append(conn)

    def forget(self, conn) -> None:
        self.holders.pop(conn, None)
        if conn in self.waiting:
            self.waiting.remove(conn)
        self._grant()

    def _take(self, conn) -> None:
        self.holders[conn] = grant = next(self._grants)
        asyncio.get_running_loop().call_later(self.slice_s, self._expire, conn, grant)

    def _grant(self) -> None:
        while self.waiting and len(self.holders) < self.slots:
            conn = self.waiting.popleft()
            if conn.transport.is_closing():
                continue
            self._take(conn)
            messages = getattr(conn, "recv_messages", None)
            if not getattr(messages, "paused", False):  # not paused by websockets' own queue
                conn.transport.resume_reading()

    def _expire(self, conn, grant: int) -> None:
        if self.holders.get(conn) != grant:
            return
        if not self.waiting:  # nobody waits: another slice
            self._take(conn)
            return
        del self.holders[conn]
        if not conn.transport.is_closing():
            conn.transport.pause_reading()
            self.waiting.append(conn)
        self._grant()


class PolicyServer:
    def __init__(self, policy, host: str = "127.0.0.1", port: int = 8000,
                 api_key: str | None = None, max_batch: int = 8, max_wait_ms: float = 5.0,
                 max_frame_bytes: int = 16 << 20, seed: int | None = None,
                 max_connections: int = 64, idle_timeout: float = 300.0,
                 ping_interval: float = 20.0, decode_threads: int = 2):
        self.policy, self.host, self.port = policy, host, int(port)
        self.api_key = api_key or None
        self.max_frame = int(max_frame_bytes)
        self.max_connections = int(max_connections)
        self.idle_timeout = float(idle_timeout) or None  # 0: never
        self.ping_interval = float(ping_interval) or None
        self.need_images = bool(getattr(policy, "needs_images", True))
        self.batcher = Batcher(policy, max_batch, max_wait_ms)
        self.decoder = concurrent.futures.ThreadPoolExecutor(max(1, decode_threads),
                                                             thread_name_prefix="decode")
        #: connections past the HTTP check and not yet closed (the --max-connections count)
        self._admitted: set = set()
        self.large_frames = LargeFrameGate()
        #: connection -> [since when, what it waits for: "recv", "send", "busy", "closing"]
        self._activity: dict = {}
        self._closing: set = set()
        self._ids = itertools.count(1)
        self._errors = self._refused = 0
        self._last_note = {"errors": 0.0, "refused": 0.0}
        from bench.core.provenance import policy_identity

        # the policy's metadata with a fingerprint of every file it loaded, and its seed: a
        # client's run dir keeps this frame, so a retrained checkpoint served at the same path,
        # or another --seed, is another identity
        md = dict(policy_identity(policy), server="bench serve", wire="openpi-msgpack-numpy")
        if seed is not None:
            md["seed"] = seed
        self.metadata = json.loads(json.dumps(md, default=str))

    # --- the log (stderr): what a client is not told --------------------------------------------
    def _note(self, what: str, line: str, every_s: float = 10.0) -> None:
        now = time.monotonic()
        if now - self._last_note[what] >= every_s:
            self._last_note[what] = now
            print(f"bench serve: {line}", file=sys.stderr, flush=True)

    def _log_policy_error(self, cid: int, e: BaseException) -> None:
        self._errors += 1
        if self._errors <= TRACEBACKS_LOGGED:
            tb = "".join(traceback.format_exception(type(e), e, e.__traceback__))
            print(f"bench serve: connection {cid}: policy error ({self._errors} so far)\n{tb}",
                  file=sys.stderr, end="", flush=True)
        else:
            self._note("errors", f"{self._errors} policy errors so far (the first "
                       f"{TRACEBACKS_LOGGED} with tracebacks above); the last: {one_line(e)}")

    # --- the handshake ------------------------------------------------------------------------
    def _process_request(self, connection, request):
        if request.path.split("?")[0] == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key:
            given = request.headers.get_all("Authorization")
            if len(given) > 1:
                return connection.respond(http.HTTPStatus.BAD_REQUEST,
                                          "Bad Request: more than one Authorization header\n")
            got = given[0].encode("utf-8", "replace") if given else b""
            if not hmac.compare_digest(got, f"Api-Key {self.api_key}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "Unauthorized\n")
        from websockets.protocol import State

        self._admitted = {c for c in self._admitted if c.protocol.state is not State.CLOSED}
        if len(self._admitted) >= self.max_connections:
            self._refused += 1
            self._note("refused", f"refused {self._refused} connection(s) so far: "
                       f"{self.max_connections} open, the --max-connections limit", 60.0)
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE,
                f"Service Unavailable: the server has {len(self._admitted)} connections open, "
                f"its limit (--max-connections {self.max_connections}); retry later\n")
        self._admitted.add(connection)
        return None

    # --- one request --------------------------------------------------------------------------
    def _observation(self, msg: bytes) -> dict:
        return wire_to_obs(codec.decode(msg, codec.OBSERVATION), self.need_images)

    async def _reply(self, msg, cid: int = 0) -> bytes | str:
        if isinstance(msg, str):
            return "error: expected a binary msgpack frame, got a text frame"
        if len(msg) > self.max_frame:
            return f"error: frame of {len(msg)} bytes exceeds the limit of {self.max_frame}"
        try:
            if len(msg) <= INLINE_DECODE_BYTES:
                obs = self._observation(msg)
            else:  # off the event loop: the other connections go on meanwhile
                obs = await asyncio.get_running_loop().run_in_executor(
                    self.decoder, self._observation, msg)
        except (codec.DecodeError, ValueError, TypeError, KeyError) as e:
            return f"error: malformed observation: {_clip(str(e).strip() or repr(e))}"
        try:
            actions, ms, n = await self.batcher.submit(obs)
            actions = np.asarray(actions, dtype=np.float64)
        except (Exception, RunStopped) as e:  # a relayed remote's RunStopped reaches its client too
            self._log_policy_error(cid, e)
            return f"error in policy inference: {one_line(e)}"
        if actions.ndim == 1 and actions.shape[0] == 7:
            actions = actions[None]
        if actions.ndim != 2 or actions.shape[1] != 7 or actions.shape[0] < 1:
            return f"error in policy inference: actions of shape {list(actions.shape)}, expected [H, 7]"
        return {"actions": actions, "server_timing": {"infer_ms": ms, "batch_size": n}}

    # --- one connection -----------------------------------------------------------------------
    async def _send(self, ws, data) -> None:
        self._activity[ws] = [time.monotonic(), "send"]
        await ws.send(data)
        self._activity[ws][1] = "busy"

    async def _handler(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        cid = next(self._ids)
        try:
            await self._send(ws, codec.encode(self.metadata))
            prev_total = None
            while True:
                await asyncio.sleep(0)  # one frame per turn of the loop: queued frames of one
                self._activity[ws] = [time.monotonic(), "recv"]  # connection wait their turn
                msg = await ws.recv()
                self._activity[ws][1] = "busy"
                t0 = time.perf_counter()
                reply = await self._reply(msg, cid)
                if isinstance(reply, dict):
                    if prev_total is not None:
                        reply["server_timing"]["prev_total_ms"] = prev_total
                    reply = codec.encode(reply)
                await self._send(ws, reply)
                prev_total = (time.perf_counter() - t0) * 1e3
        except ConnectionClosed:
            pass
        finally:
            self._admitted.discard(ws)
            self._activity.pop(ws, None)

    async def _sweep_idle(self) -> None:
        """Every so often: close a connection that has sent no frame for --idle-timeout s (with
        the reason), and cut one whose reply has waited that long for the client to read it.
        (One task for all connections: no timer per frame.)"""
        idle = self.idle_timeout
        while True:
            await asyncio.sleep(min(1.0, idle / 4))
            now = time.monotonic()
            for ws, (since, phase) in list(self._activity.items()):
                if phase == "busy" or phase == "closing" or now - since < idle:
                    continue  # a request in the policy's hands is the server's time, not idle
                self._activity[ws][1] = "closing"
                if phase == "recv":
                    task = asyncio.get_running_loop().create_task(
                        ws.close(1000, f"idle for {idle:g} s (--idle-timeout)"))
                    self._closing.add(task)  # held until done (the loop keeps weak refs only)
                    task.add_done_callback(self._closing.discard)
                else:  # its socket buffers are full: no close frame would get through
                    ws.transport.abort()

    def _connection_class(self):
        """websockets' connection: cut at once past the TCP limit (connections that have not
        finished their handshake count too: a flood of them cannot use up the descriptors),
        reading large frames in turns (LargeFrameGate), with its keepalive pings jittered."""
        from websockets.asyncio.server import ServerConnection

        limit = self.max_connections + HANDSHAKE_SLACK
        gate = self.large_frames

        class Capped(ServerConnection):
            def connection_made(self, transport) -> None:
                super().connection_made(transport)
                if len(self.server.handler_tasks) > limit:
                    transport.abort()
                if self.ping_interval:  # jittered: connections opened together are not all
                    self.ping_interval *= random.uniform(0.5, 1.0)  # pinged, or cut, at once

            def data_received(self, data: bytes) -> None:
                super().data_received(data)
                gate.after_data(self)

            def connection_lost(self, exc) -> None:
                super().connection_lost(exc)
                gate.forget(self)

        return Capped

    async def serve_forever(self, ready=None) -> None:
        from websockets.asyncio.server import serve

        async with serve(self._handler, self.host, self.port, compression=None,
                         max_size=2 * self.max_frame, process_request=self._process_request,
                         max_queue=0, open_timeout=OPEN_TIMEOUT, close_timeout=5.0,
                         ping_interval=self.ping_interval, ping_timeout=self.ping_interval,
                         create_connection=self._connection_class()) as server:
            port = server.sockets[0].getsockname()[1]
            host = self.host or "*"
            print(f"bench serve: {self.policy.name} on ws://{host}:{port} "
                  f"(health: http://{host}:{port}/healthz)", file=sys.stderr, flush=True)
            if ready:
                ready(port)
            if self.idle_timeout:
                await self._sweep_idle()
            await asyncio.Future()

    def close(self) -> None:
        self.batcher.close()
        self.decoder.shutdown(wait=False, cancel_futures=True)


# --- command line -------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", required=True, help="any registered policy (bench list --policies)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only; "
                   "any other needs a key or --allow-unauthenticated)")
    p.add_argument("--port", type=int, default=8000, help="0 picks a free port")
    p.add_argument("--api-key-file", metavar="PATH",
                   help="require 'Authorization: Api-Key KEY', KEY read from PATH (default "
                   "$BENCH_API_KEY)")
    p.add_argument("--api-key", help="the key itself (other users of this machine see it in "
                   "the process list: prefer --api-key-file or $BENCH_API_KEY)")
    p.add_argument("--allow-unauthenticated", action="store_true",
                   help="serve beyond loopback without a key (a network you trust)")
    p.add_argument("--policy-arg", action="append", default=[], metavar="K=V")
    for flag in ("--checkpoint", "--stats", "--device", "--dtype"):
        p.add_argument(flag, help="passed to the policy")
    p.add_argument("--max-batch", type=int, default=8, help="requests per act_batch call")
    p.add_argument("--max-wait-ms", type=float, default=5.0, help="wait for a batch to fill")
    p.add_argument("--max-frame-bytes", type=int, default=16 << 20,
                   help=f"largest observation frame ({MIN_FRAME_BYTES}..{MAX_FRAME_BYTES})")
    p.add_argument("--max-connections", type=int, default=64,
                   help="open connections at most; one more is answered HTTP 503")
    p.add_argument("--idle-timeout", type=float, default=300.0,
                   help="close a connection that sends no frame, or reads no reply, for this "
                   "many seconds (0: never)")
    p.add_argument("--ping-interval", type=float, default=20.0,
                   help="keepalive ping every S s; a peer that misses one for S s is closed "
                   "(0: no pings)")
    p.add_argument("--seed", type=int, help="the run seed the policy is reset with, e.g. for a "
                   "WAM's noise (default: its protocol's, fastwam 42, openpi 7)")


def _seconds(value: float, flag: str) -> float:
    if not (math.isfinite(value) and value >= 0):
        raise BenchError(f"{flag} must be a number of seconds >= 0 (0: off), got {value}")
    return value


def _ensure_descriptors(max_connections: int) -> None:
    """Raise the soft open-files limit to what --max-connections needs, or say it cannot."""
    import resource

    need = max_connections + HANDSHAKE_SLACK + FD_RESERVE
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= need:
        return
    if hard == resource.RLIM_INFINITY or hard >= need:
        resource.setrlimit(resource.RLIMIT_NOFILE, (need, hard))
        return
    raise BenchError(f"--max-connections {max_connections} needs about {need} open files, but "
                     f"this process may open {hard} (ulimit -n): lower --max-connections to "
                     f"{max(1, hard - HANDSHAKE_SLACK - FD_RESERVE)} or raise the limit")


def server_key(a) -> str | None:
    """The key from --api-key-file, --api-key or $BENCH_API_KEY (one of them), checked."""
    from policies.remote import check_key, read_key_file

    if a.api_key_file and a.api_key:
        raise BenchError("--api-key and --api-key-file both give the key; give one")
    if a.api_key_file:
        return read_key_file(a.api_key_file, "--api-key-file")
    key = a.api_key or os.environ.get("BENCH_API_KEY") or None
    return check_key(key, "--api-key" if a.api_key else "$BENCH_API_KEY") if key else None


def cmd_serve(a) -> int:
    from bench.core.parsing import policy_config
    from policies import make_policy, policy_class

    if a.max_batch < 1 or not 0 <= a.max_wait_ms < float("inf"):
        raise BenchError("--max-batch must be >= 1 and --max-wait-ms >= 0 (a number)")
    if not MIN_FRAME_BYTES <= a.max_frame_bytes <= MAX_FRAME_BYTES:
        raise BenchError(f"--max-frame-bytes must be in {MIN_FRAME_BYTES}..{MAX_FRAME_BYTES} "
                         f"({MAX_FRAME_BYTES >> 20} MiB), got {a.max_frame_bytes}")
    if not 1 <= a.max_connections <= MAX_CONNECTIONS:
        raise BenchError(f"--max-connections must be in 1..{MAX_CONNECTIONS}, got "
                         f"{a.max_connections}")
    _seconds(a.idle_timeout, "--idle-timeout")
    _seconds(a.ping_interval, "--ping-interval")
    if not 0 <= a.port <= 65535:
        raise BenchError(f"--port must be in 0..65535, got {a.port}")
    if a.seed is not None and not 0 <= a.seed < 2 ** 32:  # what numpy's and MuJoCo's seeding take
        raise BenchError(f"--seed must be in 0..{2 ** 32 - 1}, got {a.seed}")
    api_key = server_key(a)
    check_bind(a.host, api_key, a.allow_unauthenticated)
    _ensure_descriptors(a.max_connections)
    config = policy_config(policy_class(a.policy), a.policy, a.policy_arg,
                           {f: getattr(a, f) for f in ("checkpoint", "stats", "device", "dtype")})
    if not is_loopback(a.host) and not api_key:
        print(f"warning: serving on {a.host or 'every interface'} without an API key "
              "(--allow-unauthenticated)", file=sys.stderr)
    policy = make_policy(a.policy, config)
    from bench.core.vocab import get_protocol

    seed = a.seed if a.seed is not None else get_protocol(policy.protocol).seed
    policy.reset(EpisodeInfo("serve", "", 0, "", seed, 0))  # one stream for the server's life
    server = PolicyServer(policy, a.host, a.port, api_key, a.max_batch, a.max_wait_ms,
                          a.max_frame_bytes, seed, max_connections=a.max_connections,
                          idle_timeout=a.idle_timeout, ping_interval=a.ping_interval)
    import gc

    # the policy and the libraries stay for the server's life: no collection walks them again,
    # so the garbage of a flood of bad frames costs short collections, not long pauses
    gc.collect()
    gc.freeze()
    try:
        asyncio.run(server.serve_forever())
    except KeyboardInterrupt:
        pass
    except OSError as e:  # the port in use, a host that does not resolve or is not this machine's
        raise BenchError(f"cannot listen on {a.host}:{a.port} ({e.strerror or e}); pick a free "
                         "--port (0: any) or a --host of this machine") from None
    finally:
        server.close()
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
