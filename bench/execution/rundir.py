"""A results directory owned by one run (or one shard of a plan) at a time.

``RunDir`` composes the pieces: ``locks`` (who may write the dir now), ``store`` (the files:
appends that survive a crash, torn-line repair, no write through a link) and ``guard`` (whether
this start's config, environment and policy match the rows already there). The row schema and
the readers live in ``bench.execution.rows`` and are importable from here too.

Opening a run dir refuses before it repairs or writes anything: a refused start changes nothing.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from bench.core.errors import BenchError
from bench.execution.guard import Guard
from bench.execution.locks import Locks
from bench.execution.rows import (COLUMNS, CSV_NAME, MANIFEST, POLICY, READ_COLUMNS, format_row,
                                  latest_by_key, read_rows, repeated_ok)
from bench.execution.store import Store, repair_torn

__all__ = ["COLUMNS", "CSV_NAME", "MANIFEST", "POLICY", "READ_COLUMNS", "RunDir", "format_row",
           "latest_by_key", "read_rows", "repair_torn", "repeated_ok"]


def _log(message: str) -> None:
    print(message, file=sys.stderr)


class RunDir:
    """A results directory owned by one run (or by one shard of a plan) at a time."""

    def __init__(self, path: str | Path, shard: str = ""):
        self.path = Path(path)
        self.shard = shard
        self.locks = Locks(self.path, shard)
        self.store = Store(self.path, shard)
        self.guard = Guard(self.store, self.locks)
        self.created = False  # open() made the directory
        self.rows_written = 0  # episode rows this start appended
        self.announced = False  # announce() said "run dir: PATH"

    def open(self, config: dict, manifest_extra: dict, check=None) -> dict[str, dict]:
        """Lock, check or write the manifest, repair a torn line; return existing rows by key.
        ``check(rows_by_key)`` may refuse the rows (by raising) before anything in the dir is
        repaired or opened for writing: a refused start changes nothing."""
        if self.path.exists() and not self.path.is_dir():
            raise BenchError(f"--out {self.path} exists and is not a directory; choose another "
                             "path")
        try:
            if self.path.is_dir():
                self.store.refuse_links()
                if not (self.path / MANIFEST).exists():
                    # before the locks: a dir that is someone's is never written into (what a
                    # sibling shard starting now may write meanwhile is ours; the check under
                    # the lock is whole)
                    self.guard.refuse_foreign(before_lock=True)
        except OSError as e:
            raise self.store.unwritable(e) from None
        try:
            self.created = not self.path.exists()
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise BenchError(f"--out {self.path} cannot be created ({e.strerror}); choose another "
                             "path") from None
        try:
            return self._open(config, manifest_extra, check)
        except OSError as e:  # a dir this user cannot write, a full disk
            self.close()
            raise self.store.unwritable(e) from None

    def _open(self, config: dict, manifest_extra: dict, check) -> dict[str, dict]:
        self.locks.take()
        try:
            if self.shard:
                other = self.locks.other_splits()
                if other:
                    raise BenchError(f"{self.path} holds shards of another split "
                                     f"({', '.join(other)}); --shard I/N must use the same N "
                                     "for every shard of a run")
            with self.locks.manifest_lock():
                self.guard.check_manifest(config, manifest_extra)
            rows = []  # a torn last line is not read, and only moved aside once nothing refuses
            for p in sorted(self.path.glob("episodes*.csv")):
                rows.extend(read_rows(p))
            self.guard.check_columns()
            done = latest_by_key(rows)
            if check:
                check(done)
            self.store.open_appenders(log=_log)
            return done
        except BaseException:
            self.close()
            raise

    def append(self, row: dict) -> None:
        self._unwritable_is_one_line(self.guard.record_resume)
        self.store.append(row)
        self.rows_written += 1

    def append_attempt(self, row: dict) -> None:
        """An attempt that errored and will be retried: kept for the record, not as a result."""
        self._unwritable_is_one_line(self.guard.record_resume)
        self.store.append_attempt(row)

    def check_fingerprint_key(self, key: str, value, who: str) -> None:
        """See ``Guard.check_fingerprint_key``; a worker that could not tell (no GL context)
        reports None: nothing to compare."""
        if value is not None:
            self._unwritable_is_one_line(self.guard.check_fingerprint_key, key, value, who)

    def check_policy(self, identity: dict) -> None:
        """See ``Guard.check_policy``."""
        self._unwritable_is_one_line(self.guard.check_policy, identity)

    def _unwritable_is_one_line(self, fn, *args) -> None:
        try:
            fn(*args)
        except OSError as e:
            raise self.store.unwritable(e) from None

    def discard_if_unused(self) -> bool:
        """After a failed start: remove the run dir this run created if it holds no row. Only a
        whole run does (it holds the lock exclusively; a shard's siblings may be writing), and
        it moves the dir aside before emptying it, still holding the lock, so no other run can
        open the path in between."""
        if not self.created or self.shard or not self.locks.fds or self.store.has_rows():
            return False
        aside = self.path.with_name(f".{self.path.name}.discarded{os.getpid()}")
        try:
            os.rename(self.path, aside)
        except OSError:
            return False
        for p in [aside / MANIFEST, aside / POLICY, *aside.glob("episodes*.csv"),
                  *aside.glob("attempts*.csv"), *aside.glob(".lock*"),
                  aside / ".manifest.lock"]:
            p.unlink(missing_ok=True)
        self.close()
        for sub in ("videos", "traces", "recordings"):  # swept, so empty
            for d in (aside / sub / ".partial", aside / sub):
                try:
                    d.rmdir()
                except OSError:
                    break
        try:
            aside.rmdir()
        except OSError:  # something else was in it: put it back
            os.rename(aside, self.path)
            return False
        return True

    def announce(self) -> None:
        """Say "run dir: PATH" once, when the run is under way (its first worker has loaded the
        policy, or there is nothing left to run): a start that fails before then (a policy that
        cannot load, say) is one error line, not three."""
        if not self.announced:
            self.announced = True
            print(f"run dir: {self.path}", file=sys.stderr, flush=True)

    def close(self) -> None:
        self.store.close()
        self.locks.release()
