"""A run dir's files on disk: whole-file writes, crash-safe appends, torn-line repair, reads.

Guarantees:
- Nothing is written through a symbolic link. ``refuse_links`` checks the dir's own names before
  anything is read or written, and every file is opened with ``O_NOFOLLOW`` (a link made in
  between is refused too), so a link planted as episodes.csv, .lock or manifest.json that
  points elsewhere is one error line, never a target truncated, appended to or replaced.
- A whole file (the manifest, policy.json) is written to a temp file that ``mkstemp`` creates in
  the dir (exclusively, under a name no one can guess beforehand), fsynced, then renamed over
  its target (a rename replaces a link, never what it points to) and the dir fsynced.
- A row is formatted whole and written with one ``write`` call, then flushed and fsynced, so a
  crash leaves at most one torn last line; ``repair_torn`` moves it to ``NAME.torn``.
- A file an older version wrote (its header a prefix of COLUMNS, ``rows.SCHEMAS``) is given
  today's header before anything is appended (``upgrade_header``): a copy with the new first
  line and every byte after it unchanged, fsynced, renamed over it, by the run that holds the
  file (under the run-dir lock). Its old rows then read with empty new fields, and a row is
  never appended under a header it does not match.
"""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

from bench.core.errors import BenchError
from bench.core.fsutil import fsync_dir
from bench.execution.rows import COLUMNS, MANIFEST, POLICY, SCHEMAS, format_row

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)

#: what the names of a run dir's own files start with: none of them may be a link
OWN_NAMES = (".lock", ".manifest.lock", f".{MANIFEST}.tmp", f".{POLICY}.tmp", MANIFEST, POLICY,
             "episodes", "attempts")


def link_error(path) -> BenchError:
    return BenchError(f"{path} is a symbolic link; a run dir's files are never written through "
                      "one (that would change the file it points to): remove the link, or pass "
                      "a new --out")


def nofollow(path, flags: int, mode: int = 0o666) -> int:
    """``os.open`` that refuses a link at ``path``; also the ``opener`` of ``open()``, so every
    file object of a run dir is opened through it."""
    try:
        return os.open(path, flags | _NOFOLLOW | os.O_CLOEXEC, mode)
    except OSError as e:
        if e.errno == errno.ELOOP or os.path.islink(path):
            raise link_error(path) from None
        raise


def read_text(path: Path) -> str:
    with open(path, encoding="utf-8", opener=nofollow) as f:
        return f.read()


def write_whole(path: Path, text: str) -> None:
    """Write a whole file or nothing, never through a link (see the module's guarantees)."""
    tmp = _complete_temp(path, text)
    try:
        os.replace(tmp, path)
    except BaseException:
        _unlink(tmp)
        raise
    fsync_dir(path.parent)


def create_whole(path: Path, text: str) -> bool:
    """Create ``path`` whole unless it exists (False then): a hard link of a complete temp file,
    so of two processes creating it at once exactly one wins and no one sees it half-written."""
    tmp = _complete_temp(path, text)
    try:
        os.link(tmp, path)
    except FileExistsError:
        return False
    finally:
        _unlink(tmp)
    fsync_dir(path.parent)
    return True


def _complete_temp(path: Path, text: str | bytes, mode: int | None = None) -> str:
    """A temp file beside ``path`` holding ``text``, fsynced, with the mode a plain ``open``
    would give it (mkstemp makes it 0600: the manifest must stay readable as before)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), (0o666 & ~_umask()) if mode is None else mode)
            f.write(text.encode("utf-8") if isinstance(text, str) else text)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        _unlink(tmp)
        raise
    return tmp


def header_columns(path: Path) -> list[str] | None:
    """The columns a rows file's first line names; None for an empty file or a torn header."""
    with open(path, "rb", opener=nofollow) as f:
        first = f.readline()
    if not first.endswith(b"\n"):
        return None
    return first.decode("utf-8", errors="replace").rstrip("\r\n").split(",")


def older_header(cols: list[str] | None) -> bool:
    """Whether a header is one an older version of the harness wrote (a prefix of COLUMNS)."""
    return cols is not None and len(cols) in SCHEMAS and len(cols) < len(COLUMNS) \
        and cols == COLUMNS[:len(cols)]


def upgrade_header(path: Path, log=print) -> bool:
    """Give a rows file written by an older version today's header, its rows' bytes unchanged
    (see the module's guarantees); False when it has it already (or no header yet)."""
    if not path.is_file() or not older_header(header_columns(path)):
        return False
    with open(path, "rb", opener=nofollow) as f:
        data = f.read()
        mode = os.fstat(f.fileno()).st_mode & 0o7777
    old, _, rest = data.partition(b"\n")
    tmp = _complete_temp(path, (",".join(COLUMNS) + "\n").encode("utf-8") + rest, mode)
    try:
        os.replace(tmp, path)
    except BaseException:
        _unlink(tmp)
        raise
    fsync_dir(path.parent)
    n = len(old.split(b","))
    log(f"note: {path} was written by an older version ({n} columns): its header now names "
        f"this version's {len(COLUMNS)} (+ {', '.join(COLUMNS[n:])}); its rows are kept as "
        "they were, their new fields empty")
    return True


def _umask() -> int:
    """This process's umask, read without setting it (``os.umask`` would, racing threads)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


def _unlink(path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def repair_torn(path: Path, log=print) -> int:
    """If the file does not end in a newline, move the torn tail aside; return bytes moved."""
    if not path.is_file() or path.stat().st_size == 0:
        return 0
    with open(path, "rb+", opener=nofollow) as f:
        data = f.read()
        if data.endswith(b"\n"):
            return 0
        cut = data.rfind(b"\n") + 1
        tail = data[cut:]
        with open(str(path) + ".torn", "ab", opener=nofollow) as q:
            q.write(tail + b"\n")
            q.flush()
            os.fsync(q.fileno())
        f.truncate(cut)
        f.flush()
        os.fsync(f.fileno())
    log(f"warning: {path} ended in a torn line ({len(tail)} bytes, from an interrupted write); "
        f"moved it to {path.name}.torn; that episode will be run again")
    return len(tail)


class Store:
    """The files one run (or one shard) writes in its run dir: episodes and attempts."""

    def __init__(self, path: str | Path, shard: str = ""):
        self.path = Path(path)
        self.shard = shard
        suffix = f".{shard}" if shard else ""  # e.g. episodes.shard0of2.csv
        self.csv_path = self.path / f"episodes{suffix}.csv"
        self.errors_path = self.path / f"attempts{suffix}.csv"
        self._csv = self._att = None

    def refuse_links(self) -> None:
        """Before anything in the dir is read or written: none of its own files is a link."""
        for p in sorted(self.path.iterdir()):
            if p.name.startswith(OWN_NAMES) and p.is_symlink():
                raise link_error(p)

    def has_rows(self) -> bool:
        """Any episode or attempt row (beyond a header line) in any file of this run dir."""
        for p in [*self.path.glob("episodes*.csv"), *self.path.glob("attempts*.csv"),
                  *self.path.glob("*.torn")]:
            with open(p, "rb", opener=nofollow) as f:
                if f.read().count(b"\n") > (0 if p.suffix == ".torn" else 1):
                    return True
        return False

    def open_appenders(self, log) -> None:
        """Repair torn lines, then open episodes.csv and attempts.csv for appending (a header
        first in a new file). A whole run holds the dir alone, so it also repairs the files of
        shards that died mid-write (their torn episode is in its plan and runs again); a shard
        repairs its own."""
        mine = [self.csv_path, self.errors_path] if self.shard else sorted(
            {self.csv_path, self.errors_path, *self.path.glob("episodes.shard*of*.csv"),
             *self.path.glob("attempts.shard*of*.csv")})
        for p in mine:
            repair_torn(p, log=log)
            upgrade_header(p, log=log)
        header = ",".join(COLUMNS) + "\n"
        self._csv, self._att = self._appender(self.csv_path), self._appender(self.errors_path)
        for f in (self._csv, self._att):
            if f.tell() == 0:
                self._write(f, header)

    @staticmethod
    def _appender(path: Path):
        return open(path, "a", newline="", encoding="utf-8", errors="backslashreplace",
                    opener=nofollow)

    @staticmethod
    def _write(f, text: str) -> None:
        try:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        except OSError as e:  # a full disk: a torn line at worst, repaired on resume
            raise BenchError(f"cannot write {f.name} ({e.strerror}); the rows so far are kept: "
                             "free space and rerun the same command to resume") from None

    def append(self, row: dict) -> None:
        self._write(self._csv, format_row(row))

    def append_attempt(self, row: dict) -> None:
        self._write(self._att, format_row(row))

    def unwritable(self, e: OSError) -> BenchError:
        return BenchError(f"--out {self.path} cannot be written ({e.strerror}: {e.filename}); "
                          "choose a path this user can write, or free space")

    def close(self) -> None:
        for f in (self._csv, self._att):
            if f:
                try:
                    f.close()
                except OSError:  # a full disk: the row that did not fit was reported already
                    pass
        self._csv = self._att = None
