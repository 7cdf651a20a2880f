"""Who may write a run dir now: one whole run, or the shards of one split of its plan.

A whole run holds ``.lock`` exclusively (its pid written in it); a shard holds ``.lock`` shared
and its own ``.lock.shardIofN`` exclusively, so shards of one split run side by side and a
whole run or a shard of another split is refused. ``.manifest.lock`` serialises every reader
and writer of the manifest and policy.json across them. The lock files are opened without
following a link (``store.nofollow``), so a planted link is never truncated.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from pathlib import Path

from bench.core.errors import BenchError
from bench.execution.store import _NOFOLLOW, nofollow


def _flock_nb(fd: int, mode: int) -> bool:
    try:
        fcntl.flock(fd, mode | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _flock_shared(fd: int, patience_s: float = 2.0) -> bool:
    """A shard's shared hold on .lock. A sibling shard holds it exclusively for an instant while
    it checks that it is alone (``Locks.alone``); that must not read as "in use", so a blocked
    attempt is retried for ``patience_s``. A whole run holds it for good and is still refused."""
    end = time.monotonic() + patience_s
    while not _flock_nb(fd, fcntl.LOCK_SH):
        if time.monotonic() > end:
            return False
        time.sleep(0.02)
    return True


def _held(path: Path) -> bool:
    """Whether another process holds a lock on ``path`` now."""
    try:
        fd = os.open(path, os.O_RDONLY | _NOFOLLOW | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


class Locks:
    """The locks one run (or one shard) holds on its run dir while it writes there."""

    def __init__(self, path: Path, shard: str = ""):
        self.path, self.shard = Path(path), shard
        self.own = self.path / (f".lock.{shard}" if shard else ".lock")
        self.fds: list[int] = []

    def take(self) -> None:
        """Take this run's locks, or raise "in use" (holding none)."""
        self.fds = []
        locks = [(self.path / ".lock", fcntl.LOCK_SH if self.shard else fcntl.LOCK_EX)]
        if self.shard:
            locks.append((self.own, fcntl.LOCK_EX))
        for path, mode in locks:
            fd = nofollow(path, os.O_RDWR | os.O_CREAT, 0o644)
            if not (_flock_shared(fd) if mode == fcntl.LOCK_SH else _flock_nb(fd, mode)):
                holder = os.read(fd, 64).decode(errors="replace").strip() or "?"
                os.close(fd)
                self.release()
                raise self._in_use(holder) from None
            if mode == fcntl.LOCK_EX:
                os.ftruncate(fd, 0)
                os.write(fd, str(os.getpid()).encode())
            self.fds.append(fd)

    def _in_use(self, holder: str) -> BenchError:
        shards = sorted(p.name[len(".lock."):] for p in self.path.glob(".lock.shard*")
                        if p != self.own and _held(p))
        # shards hold .lock shared and write no pid into it: name them instead
        who = f"shards {', '.join(shards)}" if shards and not self.shard else f"pid {holder}"
        return BenchError(f"{self.path} is in use by another run ({who}); wait for it, or give "
                          "this run its own --out (or run --shard I/N shards of the same plan)")

    def other_splits(self) -> list[str]:
        """The files and held locks of shards of another N than this shard's. A shard of another
        N that started at the same moment has no file yet, but it holds its lock (taken before
        either looked): at least one of the two sees the other."""
        n = self.shard.split("of")[1]
        other = {p.name for p in self.path.glob("episodes.shard*of*.csv")
                 if p.name.rsplit("of", 1)[1] != f"{n}.csv"}
        other |= {p.name for p in self.path.glob(".lock.shard*of*")
                  if p.name.rsplit("of", 1)[1] != n and _held(p)}
        return sorted(other)

    def alone(self) -> bool:
        """No other run or shard holds this dir: a whole run holds .lock exclusively; a shard
        tries to turn its shared hold into an exclusive one (and back), which fails while a
        sibling shard holds it. Losing the shared hold in between is refused as in use."""
        if not self.shard:
            return True
        fd = self.fds[0]
        alone = _flock_nb(fd, fcntl.LOCK_EX)
        if not _flock_shared(fd):
            raise BenchError(f"{self.path} is in use by another run; wait for it, or give this "
                             "run its own --out") from None
        return alone

    @contextlib.contextmanager
    def manifest_lock(self):
        """The dir-wide lock under which the manifest and policy.json are read, compared and
        written (two shards starting at once must not both write theirs)."""
        fd = nofollow(self.path / ".manifest.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)

    def release(self) -> None:
        for fd in self.fds:
            os.close(fd)
        self.fds = []
