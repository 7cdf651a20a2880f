"""Test helpers: ``bench serve`` in a subprocess, and tiny in-process websocket peers."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServeProcess:
    """``python -m policies.serve ...`` with its stderr in a file; ``port`` once it listens."""

    def __init__(self, *args: str, log: Path, port: int = 0, env: dict | None = None):
        self.log = Path(log)
        self._f = self.log.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "policies.serve", "--port", str(port), *args], cwd=REPO,
            stdout=self._f, stderr=subprocess.STDOUT, env=dict(os.environ, **(env or {})))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            m = re.search(r"on ws://([\d.]+):(\d+)", self.log.read_text())
            if m:
                self.host, self.port = m.group(1), int(m.group(2))
                self.url = f"ws://{self.host}:{self.port}"
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"bench serve did not start:\n{self.log.read_text()[-2000:]}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._f.close()


class FakeServer:
    """A websockets.sync server in a thread; ``handler(conn)`` plays the server's part."""

    def __init__(self, handler, port: int = 0, **kw):
        from websockets.sync.server import serve

        self.server = serve(handler, "127.0.0.1", port, compression=None, max_size=None, **kw)
        self.port = self.server.socket.getsockname()[1]
        self.url = f"ws://127.0.0.1:{self.port}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.server.shutdown()
        self.thread.join(10)


# --- stand-in policies for `bench serve --policy tests.standins.serving:NAME` -------------------
import numpy as np  # noqa: E402

from policies.base import Policy  # noqa: E402


class Instant(Policy):
    """Answers at once with a [5, 7] chunk; reads nothing, so a round trip is all transport."""

    name = "instant"
    needs_images = False

    def act(self, obs):
        return np.zeros((5, 7))


class Slow(Instant):
    """Takes ``delay`` s per request (a model that is busy while frames queue up)."""

    name = "slow"

    def __init__(self, delay: float = 1.0):
        super().__init__(delay=float(delay))
        self.delay = float(delay)

    def act(self, obs):
        time.sleep(self.delay)
        return super().act(obs)


class Stacking(Policy):
    """Batched like a real model: stacks every request's state into one array, and refuses a
    prompt it cannot take (``poison``) or a state that is not finite, for the whole batch."""

    name = "stacking"
    batched = True
    needs_images = False

    def act(self, obs):
        return self.act_batch([obs])[0]

    def act_batch(self, observations):
        time.sleep(0.02)
        if any(o["instruction"] == "poison" for o in observations):
            raise ValueError("the tokenizer cannot take 'poison'")
        state = np.stack([np.concatenate([o["eef_pos"], o["eef_quat"], o["gripper_qpos"],
                                          o["joint_pos"]]) for o in observations])
        if not np.isfinite(state).all():
            raise FloatingPointError("non-finite state in the batch")
        return [np.full((4, 7), s[0]) for s in state]


def _forward(obs):
    raise RuntimeError("model exploded\n(a second line the client is not sent)")


class Exploding(Instant):
    """Raises deep inside for the prompt ``explode`` (a model's error with a traceback)."""

    name = "exploding"

    def act(self, obs):
        if obs["instruction"] == "explode":
            _forward(obs)
        return super().act(obs)


# --- a websocket peer on a plain socket, for peers no library would be --------------------------
_HANDSHAKE = ("GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n")


def ws_frame(payload: bytes, opcode: int = 2, length: int | None = None) -> bytes:
    """One client frame (FIN set, masked with the all-zero key, so the payload goes as is);
    ``length`` declares another length than the payload's."""
    n = len(payload) if length is None else length
    if n < 126:
        head = bytes([0x80 | opcode, 0x80 | n])
    elif n < 1 << 16:
        head = bytes([0x80 | opcode, 0xFE]) + n.to_bytes(2, "big")
    else:
        head = bytes([0x80 | opcode, 0xFF]) + n.to_bytes(8, "big")
    return head + b"\0\0\0\0" + payload


class RawPeer:
    """A websocket client written by hand on a socket: it reads only when told to (so it can be
    a client that never reads), answers the pings it reads unless ``pong=False``, and sends
    whatever frames it is given."""

    def __init__(self, port: int, headers: str = "", timeout: float = 10.0,
                 rcvbuf: int | None = None, pong: bool = True):
        self.pong = pong
        self.sock = socket.socket()
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(timeout)
        self.sock.connect(("127.0.0.1", port))
        self.sock.sendall((_HANDSHAKE + headers + "\r\n").encode())
        buf = b""
        while b"\r\n\r\n" not in buf:
            chunk = self.sock.recv(65536)
            if not chunk:
                break
            buf += chunk
        head, _, self.buf = buf.partition(b"\r\n\r\n")
        self.pos = 0
        self.status = int(head.split(b" ", 2)[1]) if head.startswith(b"HTTP/") else 0
        self.head = head.decode("latin-1")
        self.frames_read = 0

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def _fill(self) -> bool:
        chunk = self.sock.recv(1 << 20)
        if not chunk:
            return False
        self.buf = self.buf[self.pos:] + chunk
        self.pos = 0
        return True

    def read_frame(self):
        """(opcode, payload) of the next server frame; None at the end of the stream."""
        while True:
            b, p = self.buf, self.pos
            if len(b) - p >= 2:
                n, at = b[p + 1] & 0x7F, p + 2
                if n == 126 and len(b) - p >= 4:
                    n, at = int.from_bytes(b[p + 2:p + 4], "big"), p + 4
                elif n == 127 and len(b) - p >= 10:
                    n, at = int.from_bytes(b[p + 2:p + 10], "big"), p + 10
                if (n < 126 or at > p + 2) and len(b) >= at + n:
                    self.pos = at + n
                    self.frames_read += 1
                    return b[p] & 0x0F, b[at:at + n]
            if not self._fill():
                return None

    def read_messages(self, count: int) -> list:
        """The next ``count`` data frames (pings skipped), fewer if the stream ends."""
        out = []
        while len(out) < count:
            f = self.read_frame()
            if f is None:
                break
            if f[0] == 9 and self.pong:
                self.send(ws_frame(bytes(f[1]), 10))
            elif f[0] in (1, 2, 8):
                out.append(f)
                if f[0] == 8:
                    break
        return out

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


def rss_mb(pid: int, field: str = "VmRSS") -> float:
    """A process's resident memory (VmRSS), or its peak so far (VmHWM), in MiB, from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise KeyError(field)


# --- an honest client in its own process (its timings free of the test's threads) --------------
def honest_client(url: str, every_s: float = 0.01) -> None:
    """Round trips of a 224x224 LIBERO observation: 50 first (the baseline), then ``ready`` on
    stdout, then one every ``every_s`` until stdin closes; then one JSON line: the round trips in
    ms, ``[baseline, storm, when]`` (``when``: each storm trip's time.monotonic() at its start).
    A reply that is not actions, or none in 10 s, is a failure line."""
    import json

    from policies import codec
    from policies.remote import ws_connect

    obs = {"observation/image": np.zeros((224, 224, 3), np.uint8),
           "observation/wrist_image": np.full((224, 224, 3), 9, np.uint8),
           "observation/state": np.linspace(-0.5, 0.5, 8), "prompt": "pick up the bowl"}
    frame = codec.encode(obs)
    conn = ws_connect(url, max_size=None, open_timeout=10)
    conn.recv(timeout=10)
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()

    def trip() -> float:
        t = time.perf_counter()
        conn.send(frame)
        reply = conn.recv(timeout=10)
        ms = (time.perf_counter() - t) * 1e3
        if isinstance(reply, str) or "actions" not in codec.decode(reply):
            raise RuntimeError(f"not a reply: {reply[:200]!r}")
        return ms

    try:
        base = [trip() for _ in range(50)]
        print("ready", flush=True)
        storm, when = [], []
        while not done.is_set():
            when.append(time.monotonic())
            storm.append(trip())
            time.sleep(every_s)
        print(json.dumps([base, storm, when]), flush=True)
    except Exception as e:
        print(json.dumps({"failed": f"{type(e).__name__}: {e}"}), flush=True)


if __name__ == "__main__":
    honest_client(sys.argv[1])
