"""``remote``: any policy served over the openpi websocket protocol (``bench serve``, openpi).

Wire: connect (``Authorization: Api-Key ...`` if a key is set), read the metadata frame, then per
query send an observation dict and read ``{"actions": [H, 7], ...}``; a text frame is an error.

Non-obvious behaviours:
- Defaults are openpi's LIBERO client: ``observation/image``, ``observation/wrist_image`` (uint8,
  resized client-side to 224 with openpi's resize_with_pad; ``send_size=0`` sends as rendered),
  ``observation/state`` (8-D float64: eef pos, axis-angle, gripper qpos) and ``prompt``.
- A lost connection fails the episode with an EpisodeError (the runner retries the episode from
  its reset, so no episode continues on a half-broken stream); ``reset`` and the constructor
  (re)connect with bounded exponential backoff and then give up with a clear message. A server
  that is not up yet (refused, HTTP 5xx) is waited for up to ``connect_wait`` s (480, inside
  the 600 s a worker has to start), as openpi's own client waits for a server that loads its
  model before it listens.
- The API key comes from ``$BENCH_API_KEY`` or a file (policy arg ``api_key_file=PATH``), never
  from a literal ``api_key=`` (refused: policy args land in the run's manifest). Neither the key
  nor the file's path or fingerprint is in ``metadata()``.
- Frames from the server are decoded within ``codec.SERVER_FRAME``'s element limits.
- One request, one reply: openpi's protocol has no request ids, so a frame the client did not
  ask for would put every later reply one request off. A frame found waiting before a request
  is sent, or a second frame found right after a reply, fails the episode (EpisodeError, retried
  after a reconnect: one of its replies may have been the wrong one); at ``reset`` a waiting
  frame, or a connection the server closed (``--idle-timeout``), just means a reconnect.
"""

from __future__ import annotations

import errno
import os
import socket
import sys
import threading
import time
from typing import Any

import numpy as np

from bench.core.errors import BenchError, EpisodeError, RunStopped
from policies import codec
from policies.base import EpisodeInfo, Policy
from policies.wam import proprio_state

#: exchanges in a row with no reply in time (each after its timeout) before the run stops
SILENT_LIMIT = 3
DEFAULT_KEYS = {"image_key": "observation/image", "wrist_key": "observation/wrist_image",
                "state_key": "observation/state", "prompt_key": "prompt"}


def resize_with_pad(img: np.ndarray, size: int) -> np.ndarray:
    """openpi_client.image_tools.resize_with_pad for one uint8 image (PIL bilinear, zero pad)."""
    h, w = img.shape[:2]
    if (h, w) == (size, size):
        return img
    from policies.wam import _pil

    Image = _pil()
    ratio = max(w / size, h / size)
    rw, rh = int(w / ratio), int(h / ratio)
    small = Image.fromarray(np.ascontiguousarray(img)).resize((rw, rh), Image.BILINEAR)
    out = Image.new(small.mode, (size, size), 0)
    out.paste(small, ((size - rw) // 2, (size - rh) // 2))
    return np.asarray(out)


def check_key(key: str, where: str) -> str:
    """An API key that an ``Authorization`` header can carry, or a one-line BenchError."""
    if not key or any(not 0x21 <= ord(c) <= 0x7E for c in key):
        raise BenchError(f"the API key from {where} must be one word of printable ASCII (no "
                         "spaces or control characters)")
    return key


def read_key_file(path: str, where: str = "api_key_file") -> str:
    """The key in ``path`` (surrounding whitespace, e.g. a final newline, dropped)."""
    try:
        with open(path, encoding="utf-8") as f:
            key = f.read(4096).strip()
    except (OSError, UnicodeDecodeError) as e:
        why = e.strerror if isinstance(e, OSError) and e.strerror else type(e).__name__
        raise BenchError(f"cannot read the API key from {where} {path!r} ({why}); give a "
                         "readable file holding the key (chmod 600)") from None
    return check_key(key, f"{where} {path!r}")


def _why(e: Exception | None) -> str:
    """An exception for a note, with an HTTP refusal's own reason (a 503's body says why)."""
    from websockets.exceptions import InvalidStatus

    if isinstance(e, InvalidStatus):
        body = (e.response.body or b"").decode("utf-8", "replace").strip().splitlines()
        if body:
            return f"{e}: {body[0][:200]}"
    return str(e)


LITERAL_KEY = ("api_key=... would be written to the run's manifest (its command and config); "
               "put the key in $BENCH_API_KEY or in a file given as api_key_file=PATH")


def ws_connect(url: str, **kw):
    """websockets' sync connect, without proxies or compression, on websockets 12 to 17."""
    import inspect

    from websockets.sync.client import connect

    params = inspect.signature(connect).parameters
    extra = {k: v for k, v in (("proxy", None), ("legacy", True)) if k in params}
    # No keepalive pings: openpi's server runs inference on its event loop, so an inference
    # longer than ping_interval + ping_timeout (40 s by default) would cut the connection with
    # its reply in flight; ``timeout`` bounds each reply instead. A dead peer costs 1 s to close.
    kw.setdefault("ping_interval", None)
    kw.setdefault("close_timeout", 1.0)
    return connect(url, compression=None, **extra, **kw)


def _not_up(e: Exception | None) -> bool:
    """A server that is not listening yet, or a tunnel / proxy in front of one: refused, reset
    or closed before the handshake, or HTTP 5xx (websockets' own reconnect retries these)."""
    from websockets.exceptions import InvalidMessage, InvalidStatus

    if isinstance(e, InvalidStatus):
        return e.response.status_code >= 500
    if isinstance(e, InvalidMessage):  # closed before answering the handshake
        return isinstance(e.__cause__, (EOFError, OSError))
    return isinstance(e, (ConnectionRefusedError, ConnectionResetError)) or (
        isinstance(e, OSError) and e.errno == errno.EADDRNOTAVAIL)


def _frame_bytes(md) -> bytes:
    """A metadata frame's bytes with every map's keys sorted: the same frame whatever order a
    server builds it in."""
    def canon(x):
        if isinstance(x, dict):
            return {k: canon(x[k]) for k in sorted(x, key=lambda k: (type(k).__name__, k))}
        if isinstance(x, (list, tuple)):
            return [canon(v) for v in x]
        return x

    return codec.encode(canon(md))


def _shutdown(conn) -> None:
    try:
        conn.socket.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass


class RemotePolicy(Policy):
    """A policy behind an openpi websocket server: --url ws://HOST:PORT [key: $BENCH_API_KEY or
    api_key_file=PATH]."""

    name = "remote"

    @classmethod
    def config_keys(cls) -> frozenset:
        import inspect

        return frozenset(k for k, p in inspect.signature(cls).parameters.items()
                         if p.kind is p.POSITIONAL_OR_KEYWORD)

    @classmethod
    def check_config(cls, config: dict) -> None:
        if config.get("api_key") not in (None, ""):
            raise ValueError(LITERAL_KEY)
        if config.get("api_key_file"):  # a missing file fails here, not in every worker
            read_key_file(str(config["api_key_file"]))

    def __init__(self, url: str = "", api_key: str | None = None, api_key_file: str = "",
                 image_key: str = DEFAULT_KEYS["image_key"],
                 wrist_key: str = DEFAULT_KEYS["wrist_key"],
                 state_key: str = DEFAULT_KEYS["state_key"],
                 prompt_key: str = DEFAULT_KEYS["prompt_key"], send_size: int = 224,
                 timeout: float = 120.0, retries: int = 4, backoff: float = 0.5,
                 max_frame_bytes: int = 64 << 20, connect_wait: float = 480.0, **config: Any):
        super().__init__(url=url, image_key=image_key, wrist_key=wrist_key, state_key=state_key,
                         prompt_key=prompt_key, send_size=int(send_size), timeout=float(timeout),
                         retries=int(retries), backoff=float(backoff),
                         max_frame_bytes=int(max_frame_bytes), **config)
        if config:
            raise ValueError(f"unknown policy arg(s) {', '.join(sorted(config))}")
        self.check_config({"api_key": api_key})
        if not url.startswith(("ws://", "wss://")):
            raise BenchError(f"remote needs a ws://HOST:PORT url (bench run --url, or --policy-arg "
                             f"url=...), got {url!r}")
        if not (int(send_size) >= 0 and int(retries) >= 0 and float(timeout) > 0
                and float(connect_wait) >= 0 and float(backoff) >= 0):
            raise ValueError("send_size, retries, backoff and connect_wait must be >= 0 and "
                             "timeout > 0")
        # how long a server that is not up yet (refused, 5xx: loading its model, restarting) is
        # waited for, as openpi's client waits. Not in the recorded config above: it changes no
        # result, and a run dir written before it existed must resume under the same identity
        self.connect_wait = float(connect_wait)
        #: a wait that ran out: later connects (every episode's reset) do not wait again until
        #: one succeeds, so a server that died mid-run costs each episode seconds, not minutes
        self._waiting_said = self._fresh = self._gave_up = False
        #: a reply came in this process (the server has compiled: a reconnect to it is not
        #: given the connect wait again, unless it was down and came back)
        self._replied = False
        #: exchanges in a row that got no reply in time (a stuck server): at SILENT_LIMIT the
        #: run stops, instead of each later episode waiting out its timeouts
        self._silent, self._silent_s = 0, 0.0
        self.url, self.keys = url, (image_key, wrist_key, state_key, prompt_key)
        if api_key_file:
            self.api_key = read_key_file(str(api_key_file))
        else:
            env = os.environ.get("BENCH_API_KEY") or None
            self.api_key = check_key(env, "$BENCH_API_KEY") if env else None
        self.send_size, self.timeout = int(send_size), float(timeout)
        self.retries, self.backoff, self.max_frame = int(retries), float(backoff), max_frame_bytes
        self._conn = None
        self.server_metadata: dict = {}
        self._connected_once = False  # a reconnect must find the same server (metadata frame)
        try:
            self._connect()
        except EpisodeError as e:
            raise BenchError(e.message) from None

    # --- connection ---------------------------------------------------------------------------
    def _connect_once(self):
        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        conn = ws_connect(self.url, max_size=self.max_frame, additional_headers=headers,
                          open_timeout=self.timeout)
        try:  # a handshake that fails closes its socket (and the connection's threads)
            first = conn.recv(timeout=self.timeout)
            if isinstance(first, str):
                raise BenchError(f"server {self.url} refused: {first.strip()[-300:]}")
            md = codec.decode(first, codec.SERVER_FRAME)
            if not isinstance(md, dict):
                raise BenchError(f"server {self.url} sent metadata of type {type(md).__name__}, "
                                 "expected a map")
        except BaseException:
            conn.close()
            raise
        return conn, md

    def _connect(self) -> None:
        """Connect with bounded exponential backoff; EpisodeError when every try failed. A
        server that is not up yet (``_not_up``) is tried for ``connect_wait`` seconds in all, at
        most 5 s apart (until one such wait has run out; then until a connect succeeds, only
        ``retries`` more tries); other failures get ``retries`` more tries."""
        from websockets.exceptions import InvalidStatus

        last: Exception | None = None
        start, attempt, waited = time.monotonic(), 0, False
        down = False  # a try found no server listening: one that comes back compiles anew
        while True:
            if attempt:
                delay = min(5.0, max(0.05, self.backoff * 2 ** min(attempt - 1, 16)))
                if attempt > self.retries:  # past the quick tries: only waiting is left
                    if (self._gave_up or not _not_up(last)
                            or time.monotonic() - start + delay > self.connect_wait):
                        self._gave_up = self._gave_up or waited
                        break
                    if not self._waiting_said:
                        self._waiting_said = True
                        print(f"note: the policy server at {self.url} is not up yet "
                              f"({_why(last)}); "
                              f"waiting for it up to {self.connect_wait:g} s "
                              "(policy arg connect_wait)", file=sys.stderr, flush=True)
                    waited = True
                time.sleep(delay)
            attempt += 1
            try:
                conn, md = self._connect_once()
                if self._connected_once and _frame_bytes(md) != _frame_bytes(
                        self.server_metadata):  # a frame with arrays has no plain ==
                    conn.close()
                    # every later episode would hit it: the run stops (bench.errors.RunStopped)
                    raise RunStopped(f"the server at {self.url} changed: its metadata frame "
                                     "differs from the first connection's (another model or "
                                     "checkpoint behind the same URL); the rows so far came from "
                                     "the first one: serve it again and rerun to resume, or pass "
                                     "a new --out")
                self._conn, self.server_metadata, self._connected_once = conn, md, True
                self._waiting_said = self._gave_up = False  # a later outage is waited for
                # its first reply may wait for a compile (see act): the first server of this
                # process, or one that was down; never one that already sat out such a wait
                self._fresh = (not self._replied or down) and not self._silent
                return
            except InvalidStatus as e:
                if _not_up(e):  # 5xx: a proxy before a server not up yet
                    last = e
                    continue
                # 401 / 403 etc.: retrying will not help
                raise BenchError(f"server {self.url} rejected the connection: HTTP "
                                 f"{e.response.status_code} (a wrong URL, or a wrong or missing "
                                 "API key?)") from None
            except (BenchError, EpisodeError):  # refused, or another server: retrying won't help
                raise
            except codec.DecodeError as e:
                raise BenchError(f"server {self.url} sent malformed metadata: {e}") from None
            except TimeoutError as e:  # no handshake or metadata in time: stuck, or unreachable
                self._no_reply(time.monotonic() - start)
                raise EpisodeError("policy", f"server {self.url} did not complete a connection in "
                                             f"{self.timeout:g} s ({e}): is it stuck, or "
                                             "unreachable?") from None
            except Exception as e:  # refused, reset: retry
                last = e
                down = down or _not_up(e)
        raise EpisodeError("policy", f"cannot connect to {self.url} after {attempt} tries in "
                                     f"{time.monotonic() - start:.0f} s ({type(last).__name__}: "
                                     f"{_why(last)}); is the server running, and not full?")

    def _no_reply(self, waited_s: float) -> None:
        """One more exchange in a row without a reply; at SILENT_LIMIT the run stops: every
        later episode would wait out the same timeouts (hours over a suite)."""
        self._silent += 1
        self._silent_s += waited_s
        if self._silent >= SILENT_LIMIT:
            raise RunStopped(f"the policy server at {self.url} has not answered {self._silent} "
                             f"times in a row ({self._silent_s:.0f} s without a reply): it is "
                             "stuck or overloaded. The rows so far are kept: restart it (or raise "
                             "the policy arg timeout), then rerun the same command to resume")

    def _drop(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:
                pass
        self._conn = None

    # --- policy -------------------------------------------------------------------------------
    @staticmethod
    def _frame_waiting(conn) -> bool:
        """A frame is already there, before this client asked for one (it takes it)."""
        from websockets.exceptions import ConnectionClosed

        try:
            conn.recv(timeout=0)
        except (TimeoutError, ConnectionClosed):  # nothing; or closed: the send finds out
            return False
        return True

    def _out_of_step(self, where: str) -> EpisodeError:
        self._drop()
        return EpisodeError("policy", f"server {self.url} sent a frame this client did not ask "
                                      f"for ({where}): its replies would be one request off; "
                                      "the episode will be retried after reconnecting")

    def reset(self, episode: EpisodeInfo) -> None:
        from websockets.protocol import State

        conn = self._conn
        if conn is not None and (conn.protocol.state is not State.OPEN
                                 or self._frame_waiting(conn)):
            self._drop()  # closed by the server (idle), or out of step: a fresh connection
        if self._conn is None:
            self._connect()

    def observation(self, obs: dict) -> dict:
        ik, wk, sk, pk = self.keys
        img, wrist = obs["agentview_image"], obs["wrist_image"]
        if self.send_size:
            img = resize_with_pad(img, self.send_size)
            wrist = resize_with_pad(wrist, self.send_size)
        return {ik: np.ascontiguousarray(img, dtype=np.uint8),
                wk: np.ascontiguousarray(wrist, dtype=np.uint8),
                sk: proprio_state(obs, np.float64), pk: str(obs["instruction"])}

    def act(self, obs: dict) -> np.ndarray:
        from websockets.exceptions import ConnectionClosed

        if self._conn is None:
            self._connect()
        frame = codec.encode(self.observation(obs))
        if self._frame_waiting(self._conn):
            raise self._out_of_step("one was waiting before this request was sent")
        # websockets' send has no timeout: a server that stops reading would block it until the
        # episode watchdog; past ``timeout`` the socket is shut down, which ends the send
        conn = self._conn
        # openpi compiles its model on the first call and serve_policy.py does not warm up, so
        # a connection's first exchange (queued behind other workers' too, and the server reads
        # nothing while it infers) gets the connect wait, not the per-reply timeout
        limit = max(self.timeout, self.connect_wait) if self._fresh else self.timeout
        timer = threading.Timer(limit, _shutdown, args=(conn,))
        timer.daemon = True
        try:
            timer.start()
            try:
                conn.send(frame)
            finally:
                timer.cancel()
            reply = conn.recv(timeout=limit)
            self._fresh = False
            if self._frame_waiting(conn):
                raise self._out_of_step("a second frame came with this request's reply")
        except TimeoutError:
            self._drop()
            self._fresh = False
            self._no_reply(limit)
            raise EpisodeError("policy", f"server {self.url} sent no reply in {limit:g} s; the "
                                         "episode will be retried after reconnecting") from None
        except (ConnectionClosed, OSError) as e:
            self._drop()
            rcvd, sent = getattr(e, "rcvd", None), getattr(e, "sent", None)
            server_first = rcvd is not None and (sent is None or getattr(e, "rcvd_then_sent", 0))
            if server_first and rcvd.code == 1009:  # the server closed on our frame
                raise EpisodeError("policy", f"the observation ({len(frame)} bytes) is over "
                                             f"{self.url}'s frame limit; lower send_size or raise "
                                             "the server's limit") from None
            if not server_first and sent is not None and sent.code == 1009:
                raise EpisodeError("policy", f"server {self.url} sent a frame over max_frame_bytes="
                                             f"{self.max_frame}") from None
            raise EpisodeError("policy", f"lost connection to {self.url} ({type(e).__name__}: "
                                         f"{e}); the episode will be retried after reconnecting")
        self._replied, self._silent, self._silent_s = True, 0, 0.0
        if isinstance(reply, str):
            # openpi's server sends its traceback, then closes (1011): reconnect next time
            self._drop()
            last = reply.strip().splitlines()[-1] if reply.strip() else "(empty)"
            raise EpisodeError("policy", f"server error from {self.url}: {last[:400]}")
        return self.actions(reply)

    def actions(self, reply: bytes) -> np.ndarray:
        try:
            msg = codec.decode(reply, codec.SERVER_FRAME)
        except codec.DecodeError as e:
            raise EpisodeError("policy", f"server {self.url} sent garbage: {e}") from None
        if not isinstance(msg, dict) or "actions" not in msg:
            got = sorted(map(str, msg)) if isinstance(msg, dict) else type(msg).__name__
            raise EpisodeError("policy", f"server {self.url} reply has no 'actions' (got {got})")
        a = msg["actions"]
        if not isinstance(a, np.ndarray) or a.dtype.kind not in "iuf":
            raise EpisodeError("policy", f"server {self.url} sent non-numeric actions "
                                         f"({type(a).__name__})")
        if a.ndim == 1 and a.shape[0] == 7:
            a = a[None]
        if a.ndim != 2 or a.shape[1] != 7 or a.shape[0] < 1:
            raise EpisodeError("policy", f"server {self.url} sent actions of shape {list(a.shape)}"
                                         ", expected [H, 7]")
        self.last_timing = msg.get("server_timing")
        return np.array(a, dtype=np.float64)

    def metadata(self) -> dict:
        md = super().metadata()
        # no key, nor its file's path (policy_identity would fingerprint the key file)
        md["config"] = {k: v for k, v in md["config"].items()
                        if k not in ("api_key", "api_key_file")}
        md["server"] = self.server_metadata
        return md

    def close(self) -> None:
        self._drop()
