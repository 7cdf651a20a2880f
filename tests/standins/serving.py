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
