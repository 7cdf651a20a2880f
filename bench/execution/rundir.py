"""The row schema, the append-only CSV, the manifest and the run-dir lock.

Guarantees:
- A row is formatted whole and written with one ``write`` call, then flushed and fsynced, so a
  crash leaves at most one torn last line. Opening a run dir detects a torn line (no final
  newline), moves it to ``episodes.csv.torn`` with a message, and never reads it as data.
- Rows are never rewritten. A key normally has one row; ``--retry-errors`` appends a newer row
  for a key whose row is an error, and readers take the latest row per key (an ok row is never
  superseded by an error row, whatever order the files are read in).
- A cell never holds a line break (one row is one line), so a torn write is always detected.
"""

from __future__ import annotations

import collections
import contextlib
import csv
import datetime
import fcntl
import io
import json
import os
import re
import sys
import time
from pathlib import Path

from bench.core.errors import BenchError, SpecMismatch
from bench.core.fsutil import atomic_write, durable_write, fsync_dir
from bench.core.spec import canonical_json

COLUMNS = [
    "episode_key", "policy", "suite", "task_suite", "task_id", "task_name", "instruction",
    "dimension", "variant", "level", "fidelity", "init_state", "seed", "success", "status",
    "error", "steps", "wall_s", "policy_s", "attempt",
    # beyond the required set
    "scene_key", "difficulty", "flags", "protocol", "max_steps", "worker", "finished_at", "rss_mb",
]
CSV_NAME = "episodes.csv"
MANIFEST = "manifest.json"
POLICY = "policy.json"  # what the policy said it was (bench.worker.policy_identity)


def format_row(row: dict) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow([_cell(row.get(c)) for c in COLUMNS])
    return buf.getvalue()


def _cell(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(round(v, 6))
    if isinstance(v, str) and ("\n" in v or "\r" in v):
        # one row is one line, so a torn write is always a line without its newline
        # (only at these three: str.splitlines also splits on \x0c, \x85, \u2028 and others)
        parts = re.split(r"\r\n|\r|\n", v)
        return " ".join(parts[:-1] if parts[-1] == "" else parts)
    return v


def repair_torn(path: Path, log=print) -> int:
    """If the file does not end in a newline, move the torn tail aside; return bytes moved."""
    if not path.is_file() or path.stat().st_size == 0:
        return 0
    with open(path, "rb+") as f:
        data = f.read()
        if data.endswith(b"\n"):
            return 0
        cut = data.rfind(b"\n") + 1
        tail = data[cut:]
        with open(str(path) + ".torn", "ab") as q:
            q.write(tail + b"\n")
            q.flush()
            os.fsync(q.fileno())
        f.truncate(cut)
        f.flush()
        os.fsync(f.fileno())
    log(f"warning: {path} ended in a torn line ({len(tail)} bytes, from an interrupted write); "
        f"moved it to {path.name}.torn; that episode will be run again")
    return len(tail)


#: the columns readers use (the report, compare, resume); a file without them is not ours
READ_COLUMNS = {"episode_key", "policy", "suite", "task_suite", "dimension", "level", "fidelity",
                "seed", "success", "status", "error", "scene_key"}


def read_rows(path: Path, log=None) -> list[dict]:
    """Rows of one episodes.csv, in file order (a torn last line is never returned; ``log``, if
    given, is told of one). A row that cannot be counted (bad status, seed or success) is an
    error naming its file and line."""
    path = Path(path)
    if not path.is_file():
        return []
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise BenchError(f"{path} cannot be read ({e.strerror}); give this user read access "
                         "or leave the run dir out") from None
    if data and not data.endswith(b"\n"):  # cut before decoding: the cut may split a character
        data = data[: data.rfind(b"\n") + 1]
        if log:
            log(f"note: {path} ends in a partial line (a run writing it now, or one killed "
                "mid-write: resuming that run moves it aside); it is not counted")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise BenchError(f"{path} is not a UTF-8 episodes file (byte {e.start}); point at a run "
                         "dir written by `bench run`") from None
    reader = csv.DictReader(io.StringIO(text))
    if reader.fieldnames is None:
        return []
    missing = READ_COLUMNS - set(reader.fieldnames)
    if missing:
        raise BenchError(f"{path} is not an episodes file (missing columns {sorted(missing)}); "
                         "point at a run dir written by `bench run`")
    rows = []
    for i, r in enumerate(reader, start=2):
        if None in r or any(v is None for v in r.values()):
            raise BenchError(f"{path}:{i} has the wrong number of fields; the file is corrupt. "
                             "Move the bad line aside and run again")
        bad = _bad_field(r)
        if bad:
            raise BenchError(f"{path}:{i} has {bad}; the file is corrupt or edited. Move the bad "
                             "line aside and run again")
        rows.append(r)
    return rows


def _bad_field(r: dict) -> str:
    if r["status"] not in ("ok", "error"):
        return f"status {r['status']!r} (not ok or error)"
    if not r["seed"].lstrip("-").isascii() or not r["seed"].lstrip("-").isdigit():
        return f"seed {r['seed']!r} (not an integer)"
    if r["status"] == "ok" and r["success"] not in ("0", "1"):
        return f"success {r['success']!r} on an ok row (not 0 or 1)"
    if not r["episode_key"]:
        return "an empty episode_key"
    return ""


def repeated_ok(rows: list[dict]) -> list[str]:
    """Keys with more than one ok row. ``bench run`` writes one per episode (it never reruns a
    finished one), so these come from merged or edited files."""
    n = collections.Counter(r["episode_key"] for r in rows if r["status"] == "ok")
    return sorted(k for k, c in n.items() if c > 1)


def latest_by_key(rows: list[dict]) -> dict[str, dict]:
    """The row that stands for each key: the latest, except that an ok row is never superseded
    by an error row. A retry (``--retry-errors``) only ever follows an error, so this is the
    latest row in every run the harness writes, whatever order a run dir's files are read in
    (a retry after a sharded run lands in episodes.csv, which sorts before the shard files)."""
    out: dict[str, dict] = {}
    for r in rows:
        old = out.get(r["episode_key"])
        if old is None or (r["status"] == "ok" and old["status"] != "ok"):
            out[r["episode_key"]] = r
        elif r["status"] == old["status"] and (r.get("finished_at") or "") >= (
                old.get("finished_at") or ""):  # the later one (file order breaks ties)
            out[r["episode_key"]] = r
    return out


def _flock_nb(fd: int, mode: int) -> bool:
    try:
        fcntl.flock(fd, mode | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _flock_shared(fd: int, patience_s: float = 2.0) -> bool:
    """A shard's shared hold on .lock. A sibling shard holds it exclusively for an instant while
    it checks that it is alone (``RunDir._alone``); that must not read as "in use", so a blocked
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
        fd = os.open(path, os.O_RDONLY)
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


class RunDir:
    """A results directory owned by one run (or by one shard of a plan) at a time."""

    def __init__(self, path: str | Path, shard: str = ""):
        self.path = Path(path)
        self.shard = shard
        suffix = f".{shard}" if shard else ""  # e.g. episodes.shard0of2.csv
        self.csv_path = self.path / f"episodes{suffix}.csv"
        self.errors_path = self.path / f"attempts{suffix}.csv"
        self._lock_path = self.path / f".lock{suffix}"
        self._lock_fds: list[int] = []
        self.created = False  # open() made the directory
        self._policy_checked = False  # check_policy accepted a first identity in this process
        self._keys_checked: set[str] = set()  # the same for check_fingerprint_key
        self._resume: dict | None = None  # this start resumes a run: its record, not yet written
        self.rows_written = 0  # episode rows this start appended
        self.announced = False  # announce() said "run dir: PATH"

    def open(self, config: dict, manifest_extra: dict, check=None) -> dict[str, dict]:
        """Lock, check or write the manifest, repair a torn line; return existing rows by key.
        ``check(rows_by_key)`` may refuse the rows (by raising) before anything in the dir is
        repaired or opened for writing: a refused start changes nothing."""
        if self.path.exists() and not self.path.is_dir():
            raise BenchError(f"--out {self.path} exists and is not a directory; choose another path")
        if self.path.is_dir() and not (self.path / MANIFEST).exists():
            # before the locks: a dir that is someone's is never written into (what a sibling
            # shard starting now may write meanwhile is ours; the check under the lock is whole)
            self._refuse_foreign(before_lock=True)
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
            raise self._unwritable(e) from None

    def _open(self, config: dict, manifest_extra: dict, check) -> dict[str, dict]:
        self._lock()
        if self.shard:
            n = self.shard.split("of")[1]
            other = {p.name for p in self.path.glob("episodes.shard*of*.csv")
                     if p.name.rsplit("of", 1)[1] != f"{n}.csv"}
            # a shard of another N that started at the same moment has no file yet, but it holds
            # its lock (taken above, before either looked): at least one of the two refuses
            other |= {p.name for p in self.path.glob(".lock.shard*of*")
                      if p.name.rsplit("of", 1)[1] != n and _held(p)}
            other = sorted(other)
            if other:
                self.close()
                raise BenchError(f"{self.path} holds shards of another split ({', '.join(other)}); "
                                 f"--shard I/N must use the same N for every shard of a run")
        try:
            return self._open_locked(config, manifest_extra, check)
        except BaseException:
            self.close()
            raise

    def _open_locked(self, config: dict, manifest_extra: dict, check) -> dict[str, dict]:
        # two shards starting at once on a fresh dir with different options must not both
        # write their manifest
        with self._manifest_lock():
            self._check_manifest(config, manifest_extra)
        rows = []  # a torn last line is not read, and only moved aside once nothing refuses
        for p in sorted(self.path.glob("episodes*.csv")):
            rows.extend(read_rows(p))
        header = ",".join(COLUMNS)
        for p in (self.csv_path, self.errors_path):  # rows are appended in COLUMNS' order
            if p.is_file() and p.stat().st_size:
                with open(p, newline="", encoding="utf-8", errors="replace") as f:
                    first = f.readline()
                if not first.endswith("\n"):  # a torn header (the first write cut short):
                    continue                   # no row in it; moved aside below
                if first.rstrip("\r\n") != header:
                    raise BenchError(f"{p} has other columns than this version writes (another "
                                     "version of the harness wrote it); resume with that "
                                     "version, or pass a new --out")
        done = latest_by_key(rows)
        if check:
            check(done)
        # a whole run holds the dir alone, so it also repairs the files of shards that died
        # mid-write (their torn episode is in its plan and runs again); a shard repairs its own
        mine = [self.csv_path, self.errors_path] if self.shard else sorted(
            {self.csv_path, self.errors_path, *self.path.glob("episodes.shard*of*.csv"),
             *self.path.glob("attempts.shard*of*.csv")})
        for p in mine:
            repair_torn(p, log=lambda m: print(m, file=sys.stderr))
        self._csv = open(self.csv_path, "a", newline="", encoding="utf-8",
                         errors="backslashreplace")
        if self._csv.tell() == 0:
            self._write(self._csv, header + "\n")
        self._att = open(self.errors_path, "a", newline="", encoding="utf-8",
                         errors="backslashreplace")
        if self._att.tell() == 0:
            self._write(self._att, header + "\n")
        return done

    @contextlib.contextmanager
    def _manifest_lock(self):
        """The dir-wide lock under which the manifest is read, compared and written."""
        fd = os.open(self.path / ".manifest.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)

    def _alone(self) -> bool:
        """No other run or shard holds this dir: a whole run holds .lock exclusively; a shard
        tries to turn its shared hold into an exclusive one (and back), which fails while a
        sibling shard holds it. Losing the shared hold in between is refused as in use."""
        if not self.shard:
            return True
        fd = self._lock_fds[0]
        alone = _flock_nb(fd, fcntl.LOCK_EX)
        if not _flock_shared(fd):
            raise BenchError(f"{self.path} is in use by another run; wait for it, or give this "
                             "run its own --out") from None
        return alone

    def _check_manifest(self, config: dict, manifest_extra: dict) -> None:
        mpath = self.path / MANIFEST
        if mpath.is_file():
            try:
                old = json.loads(mpath.read_text(encoding="utf-8"))
            except (json.JSONDecodeError, UnicodeDecodeError):
                raise BenchError(f"{mpath} is corrupt (not JSON); move the run dir aside or "
                                 "choose another --out") from None
            if not isinstance(old, dict) or not isinstance(old.get("config"), dict) \
                    or "created" not in old:
                raise BenchError(f"{mpath} is not a manifest written by `bench run`; this is not "
                                 "a run dir of this harness: choose another --out")
            old_fp, new_fp = old.get("fingerprint") or {}, manifest_extra.get("fingerprint") or {}
            shared = sorted(set(old_fp) & set(new_fp))  # a newer harness may record more keys
            fp_diff = {k: (old_fp[k], new_fp[k]) for k in shared if old_fp[k] != new_fp[k]}
            same = canonical_json(old.get("config")) == canonical_json(config)
            if (not same or fp_diff) and not self._has_rows() and self._alone():
                # a start that failed before any episode (a bad policy arg, say): nothing to
                # keep, and the lock says no one else is writing here
                print(f"note: {self.path} holds no episode yet; its manifest is replaced by this "
                      "run's", file=sys.stderr)
                self._write_manifest(config, manifest_extra)
            elif not same:
                oc = old.get("config") or {}
                diff = sorted(k for k in set(oc) | set(config)
                              if canonical_json(oc.get(k)) != canonical_json(config.get(k)))
                hint = (f"; its seeds were {oc.get('seeds')}: pass --seed-list "
                        f"{','.join(map(str, oc.get('seeds') or []))} (--seeds N starts at the "
                        "protocol's own seed since 0.2)") if diff == ["seeds"] else ""
                raise SpecMismatch(
                    f"{self.path} holds a run with a different config (differs in: "
                    f"{', '.join(diff)}{hint}); rerun with the same options to resume, or pass "
                    "a new --out")
            elif fp_diff:
                raise SpecMismatch(
                    f"{self.path} was written in another environment (run dir vs now: {fp_diff}); "
                    "rows from different versions, renderers or input files must not mix: resume "
                    "with the same environment and files, or pass a new --out")
            else:
                # a resume: the manifest keeps the first start's command and versions, and gains
                # a record of this start once it writes a row (a start refused later, by its
                # policy or GL implementation, or one with nothing left to run, leaves none)
                self._resume = {"at": _now(), "shard": self.shard or None,
                                **{k: manifest_extra[k] for k in ("command", "versions")
                                   if k in manifest_extra}}
        else:
            self._refuse_foreign()
            self._write_manifest(config, manifest_extra)

    def _refuse_foreign(self, before_lock: bool = False) -> None:
        """A dir with no manifest is this harness's only if it holds nothing but what a start
        leaves before its manifest (locks, a temp file of a start killed mid-write); anything
        else is someone's, never written into."""
        if not before_lock and any(self.path.glob("episodes*.csv")):
            raise BenchError(f"{self.path} has episode rows but no manifest.json; it is not a run "
                             "dir of this harness: choose another --out")
        ours = (".lock", ".manifest.lock", f".{POLICY}.tmp", f".{MANIFEST}.tmp")
        foreign = sorted(p.name for p in self.path.iterdir()
                         if not p.name.startswith(ours)
                         and not (p.name.startswith("attempts") and p.suffix == ".csv"))
        if before_lock:  # only what no start of this run can have written is a reason yet
            if all(n.startswith((MANIFEST, POLICY, "episodes", "videos")) for n in foreign):
                return
        if foreign:
            more = ", ..." if len(foreign) > 3 else ""
            raise BenchError(f"--out {self.path} already holds files that are not a run "
                             f"dir's ({', '.join(foreign[:3])}{more}); choose a new or empty "
                             "dir")

    def _write_manifest(self, config: dict, manifest_extra: dict) -> None:
        manifest = {"config": config, "created": _now(), **manifest_extra}
        atomic_write(self.path / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True,
                                                      default=str), durable=True)

    def check_fingerprint_key(self, key: str, value, who: str) -> None:
        """A fingerprint entry known only once a worker runs (the GL implementation it renders
        with): the first value is recorded in the manifest (also into one written before the
        key existed), another one is refused. A dir with no rows yet takes the new value at this
        process's first check, like check_policy."""
        if value is None:  # the worker could not tell (no GL context): nothing to compare
            return
        try:
            self._check_fingerprint_key(key, value, who)
        except OSError as e:
            raise self._unwritable(e) from None

    def _unwritable(self, e: OSError) -> BenchError:
        return BenchError(f"--out {self.path} cannot be written ({e.strerror}: {e.filename}); "
                          "choose a path this user can write, or free space")

    def _check_fingerprint_key(self, key: str, value, who: str) -> None:
        first = key not in self._keys_checked
        self._keys_checked.add(key)
        mpath = self.path / MANIFEST
        # two shards starting at once on clusters with different GL drivers must not both
        # record theirs
        with self._manifest_lock():
            manifest = json.loads(mpath.read_text(encoding="utf-8"))
            fp = manifest.setdefault("fingerprint", {})
            if key in fp and fp[key] != value and not (first and not self._has_rows()
                                                        and self._alone()):
                raise SpecMismatch(
                    f"{who} runs in another environment than {self.path} was written in ({key}: "
                    f"run dir {fp[key]!r}, worker {value!r}); rows from different renderers must "
                    "not mix: give every node the same GL driver, or pass a new --out")
            if fp.get(key, object()) != value:
                fp[key] = value
                atomic_write(mpath, json.dumps(manifest, indent=2, sort_keys=True, default=str),
                             durable=True)

    def check_policy(self, identity: dict) -> None:
        """Keep the first worker's policy identity in policy.json; refuse another one, so a
        retrained checkpoint at the same path or another server at the same URL never adds rows
        to a run written by the first. Shards share the file: it is created whole or not at all
        (a hard link of a complete temp file), so two shards starting at once cannot both win.
        A dir with no rows takes a new identity, but only at this process's first check: a second
        worker that loaded another policy is refused, not written over the first."""
        try:
            self._check_policy(identity)
        except OSError as e:
            raise self._unwritable(e) from None

    def _check_policy(self, identity: dict) -> None:
        first, self._policy_checked = not self._policy_checked, True
        path = self.path / POLICY
        text = json.dumps(identity, indent=1, sort_keys=True)
        tmp = path.with_name(f".{POLICY}.tmp{os.getpid()}")
        try:
            durable_write(tmp, text)
            os.link(tmp, path)
            fsync_dir(self.path)
            return  # the first identity of this run dir
        except FileExistsError:
            pass
        finally:
            tmp.unlink(missing_ok=True)
        with self._manifest_lock():  # a sibling taking over a no-rows dir is seen whole
            try:
                old = json.loads(path.read_text(encoding="utf-8"))
            except (json.JSONDecodeError, UnicodeDecodeError):
                old = None
            if old is not None and canonical_json(old) == canonical_json(identity):
                return
            if first and not self._has_rows() and self._alone():  # nothing under the old one
                atomic_write(path, text, durable=True)
                return
        if old is None:
            raise BenchError(f"{path} is corrupt (not JSON) and {self.path} holds rows: the "
                             "policy that wrote them cannot be checked; pass a new --out")
        diff = sorted(k for k in set(old) | set(identity)
                      if canonical_json(old.get(k)) != canonical_json(identity.get(k)))
        raise SpecMismatch(
            f"{self.path} was written by another policy than the one loaded now (differs in: "
            f"{', '.join(diff)}; see {POLICY}): a retrained checkpoint, other stats or another "
            "server behind the same URL; pass a new --out")

    def _has_rows(self) -> bool:
        """Any episode or attempt row (beyond a header line) in any file of this run dir."""
        for p in [*self.path.glob("episodes*.csv"), *self.path.glob("attempts*.csv"),
                  *self.path.glob("*.torn")]:
            with open(p, "rb") as f:
                if f.read().count(b"\n") > (0 if p.suffix == ".torn" else 1):
                    return True
        return False

    def discard_if_unused(self) -> bool:
        """After a failed start: remove the run dir this run created if it holds no row. Only a
        whole run does (it holds the lock exclusively; a shard's siblings may be writing), and
        it moves the dir aside before emptying it, still holding the lock, so no other run can
        open the path in between."""
        if not self.created or self.shard or not self._lock_fds or self._has_rows():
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
        for d in (aside / "videos" / ".partial", aside / "videos"):  # swept, so empty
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

    def _lock(self) -> None:
        """A whole run holds .lock exclusively; shards hold it shared plus their own exclusively."""
        self._lock_fds = []
        locks = [(self.path / ".lock", fcntl.LOCK_SH if self.shard else fcntl.LOCK_EX)]
        if self.shard:
            locks.append((self._lock_path, fcntl.LOCK_EX))
        for path, mode in locks:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            if not (_flock_shared(fd) if mode == fcntl.LOCK_SH else _flock_nb(fd, mode)):
                holder = os.read(fd, 64).decode(errors="replace").strip() or "?"
                os.close(fd)
                self.close()
                shards = sorted(p.name[len(".lock."):] for p in self.path.glob(".lock.shard*")
                                if p != self._lock_path and _held(p))
                # shards hold .lock shared and write no pid into it: name them instead
                who = f"shards {', '.join(shards)}" if shards and not self.shard else \
                    f"pid {holder}"
                raise BenchError(
                    f"{self.path} is in use by another run ({who}); wait for it, or give "
                    "this run its own --out (or run --shard I/N shards of the same plan)") from None
            if mode == fcntl.LOCK_EX:
                os.ftruncate(fd, 0)
                os.write(fd, str(os.getpid()).encode())
            self._lock_fds.append(fd)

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
        self._record_resume()
        self._write(self._csv, format_row(row))
        self.rows_written += 1

    def append_attempt(self, row: dict) -> None:
        """An attempt that errored and will be retried: kept for the record, not as a result."""
        self._record_resume()
        self._write(self._att, format_row(row))

    def _record_resume(self) -> None:
        """Before a resumed start's first row: add it to the manifest's "resumes" (when, which
        shard, its command and versions: a later start may differ from the first in what does
        not change results, --workers, --executor, --retry-errors, and in unfingerprinted
        versions), so every row's start can be traced."""
        if self._resume is None:
            return
        resume, self._resume = self._resume, None
        mpath = self.path / MANIFEST
        try:
            with self._manifest_lock():
                manifest = json.loads(mpath.read_text(encoding="utf-8"))
                manifest.setdefault("resumes", []).append(resume)
                atomic_write(mpath, json.dumps(manifest, indent=2, sort_keys=True, default=str),
                             durable=True)
        except OSError as e:
            raise self._unwritable(e) from None

    def announce(self) -> None:
        """Say "run dir: PATH" once, when the run is under way (its first worker has loaded the
        policy, or there is nothing left to run): a start that fails before then (a policy that
        cannot load, say) is one error line, not three."""
        if not self.announced:
            self.announced = True
            print(f"run dir: {self.path}", file=sys.stderr, flush=True)

    def close(self) -> None:
        for f in (getattr(self, "_csv", None), getattr(self, "_att", None)):
            if f:
                try:
                    f.close()
                except OSError:  # a full disk: the row that did not fit was reported already
                    pass
        for fd in getattr(self, "_lock_fds", []):
            os.close(fd)
        self._lock_fds = []


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
