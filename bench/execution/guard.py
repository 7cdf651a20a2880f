"""Whether a start may add rows to a run dir: the manifest compatibility checks.

Rows of one run dir must be comparable, so a start is refused (one line, nothing changed) when
the dir holds a run of another config, was written in another environment (the fingerprint:
package versions, renderer, input files, and the GL implementation the first worker reported),
or by another policy (policy.json: a retrained checkpoint at the same path, another server at
the same URL). A dir holding no row yet is someone's failed start and is taken over instead,
but only while no sibling shard holds it and only at this process's first check. A dir without
a manifest is this harness's only if it holds nothing but what a start leaves before writing
one. A resumed start adds a record of itself to the manifest once it writes a row.
"""

from __future__ import annotations

import datetime
import json
import sys

from bench.core.errors import BenchError, SpecMismatch
from bench.core.spec import canonical_json
from bench.execution.locks import Locks
from bench.execution.rows import COLUMNS, MANIFEST, POLICY
from bench.execution.store import (Store, create_whole, nofollow, older_header, read_text,
                                   write_whole)


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _dumps(manifest: dict) -> str:
    return json.dumps(manifest, indent=2, sort_keys=True, default=str)


def _diff(old: dict, new: dict) -> list[str]:
    return sorted(k for k in set(old) | set(new)
                  if canonical_json(old.get(k)) != canonical_json(new.get(k)))


class Guard:
    """The checks of one start against the run dir it opens (see the module docstring)."""

    def __init__(self, store: Store, locks: Locks):
        self.store, self.locks = store, locks
        self.path, self.shard = store.path, store.shard
        self._policy_checked = False  # check_policy accepted a first identity in this process
        self._keys_checked: set[str] = set()  # the same for check_fingerprint_key
        self._resume: dict | None = None  # this start resumes a run: its record, not yet written

    def _takeover(self) -> bool:
        """A dir with no row that no one else holds: a failed start's, nothing to keep."""
        return not self.store.has_rows() and self.locks.alone()

    def check_manifest(self, config: dict, manifest_extra: dict) -> None:
        """Under the manifest lock: write the manifest of a new run, or check the one there."""
        mpath = self.path / MANIFEST
        if not mpath.is_file():
            self.refuse_foreign()
            self._write_manifest(config, manifest_extra)
            return
        try:
            old = json.loads(read_text(mpath))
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
        if (not same or fp_diff) and self._takeover():
            print(f"note: {self.path} holds no episode yet; its manifest is replaced by this "
                  "run's", file=sys.stderr)
            self._write_manifest(config, manifest_extra)
        elif not same:
            raise self._other_config(old.get("config") or {}, config)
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

    def _other_config(self, oc: dict, config: dict) -> SpecMismatch:
        diff = _diff(oc, config)
        hint = (f"; its seeds were {oc.get('seeds')}: pass --seed-list "
                f"{','.join(map(str, oc.get('seeds') or []))} (--seeds N starts at the "
                "protocol's own seed since 0.2)") if diff == ["seeds"] else ""
        return SpecMismatch(
            f"{self.path} holds a run with a different config (differs in: "
            f"{', '.join(diff)}{hint}); rerun with the same options to resume, or pass "
            "a new --out")

    def refuse_foreign(self, before_lock: bool = False) -> None:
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
            if all(n.startswith((MANIFEST, POLICY, "episodes", "videos", "traces", "recordings"))
                   for n in foreign):
                return
        if foreign:
            more = ", ..." if len(foreign) > 3 else ""
            raise BenchError(f"--out {self.path} already holds files that are not a run "
                             f"dir's ({', '.join(foreign[:3])}{more}); choose a new or empty "
                             "dir")

    def check_columns(self) -> None:
        """Rows are appended in COLUMNS' order: under another header they would be misread. A
        header an older version wrote (a prefix of COLUMNS) is upgraded by the store before
        anything is appended; any other is refused."""
        header = ",".join(COLUMNS)
        for p in (self.store.csv_path, self.store.errors_path):
            if p.is_file() and p.stat().st_size:
                with open(p, newline="", encoding="utf-8", errors="replace",
                          opener=nofollow) as f:
                    first = f.readline()
                if not first.endswith("\n"):  # a torn header (the first write cut short):
                    continue                   # no row in it; moved aside by the store
                if first.rstrip("\r\n") != header and not older_header(
                        first.rstrip("\r\n").split(",")):
                    raise BenchError(f"{p} has other columns than this version writes (another "
                                     "version of the harness wrote it); resume with that "
                                     "version, or pass a new --out")

    def _write_manifest(self, config: dict, manifest_extra: dict) -> None:
        manifest = {"config": config, "created": _now(), **manifest_extra}
        write_whole(self.path / MANIFEST, _dumps(manifest))

    def check_fingerprint_key(self, key: str, value, who: str) -> None:
        """A fingerprint entry known only once a worker runs (the GL implementation it renders
        with): the first value is recorded in the manifest (also into one written before the
        key existed), another one is refused. A dir with no rows yet takes the new value at this
        process's first check, like check_policy."""
        first = key not in self._keys_checked
        self._keys_checked.add(key)
        mpath = self.path / MANIFEST
        # two shards starting at once on clusters with different GL drivers must not both
        # record theirs
        with self.locks.manifest_lock():
            manifest = json.loads(read_text(mpath))
            fp = manifest.setdefault("fingerprint", {})
            if key in fp and fp[key] != value and not (first and self._takeover()):
                raise SpecMismatch(
                    f"{who} runs in another environment than {self.path} was written in ({key}: "
                    f"run dir {fp[key]!r}, worker {value!r}); rows from different renderers must "
                    "not mix: give every node the same GL driver, or pass a new --out")
            if fp.get(key, object()) != value:
                fp[key] = value
                write_whole(mpath, _dumps(manifest))

    def check_policy(self, identity: dict) -> None:
        """Keep the first worker's policy identity in policy.json; refuse another one. Shards
        share the file: it is created whole or not at all, so two shards starting at once
        cannot both win. A dir with no rows takes a new identity, but only at this process's
        first check: a second worker that loaded another policy is refused, not written over
        the first."""
        first, self._policy_checked = not self._policy_checked, True
        path = self.path / POLICY
        text = json.dumps(identity, indent=1, sort_keys=True)
        if create_whole(path, text):
            return  # the first identity of this run dir
        with self.locks.manifest_lock():  # a sibling taking over a no-rows dir is seen whole
            try:
                old = json.loads(read_text(path))
            except (json.JSONDecodeError, UnicodeDecodeError):
                old = None
            if old is not None and canonical_json(old) == canonical_json(identity):
                return
            if first and self._takeover():  # nothing was written under the old one
                write_whole(path, text)
                return
        if old is None:
            raise BenchError(f"{path} is corrupt (not JSON) and {self.path} holds rows: the "
                             "policy that wrote them cannot be checked; pass a new --out")
        raise SpecMismatch(
            f"{self.path} was written by another policy than the one loaded now (differs in: "
            f"{', '.join(_diff(old, identity))}; see {POLICY}): a retrained checkpoint, other "
            "stats or another server behind the same URL; pass a new --out")

    def record_resume(self) -> None:
        """Before a resumed start's first row: add it to the manifest's "resumes" (when, which
        shard, its command and versions: a later start may differ from the first in what does
        not change results, --workers, --executor, --retry-errors, and in unfingerprinted
        versions), so every row's start can be traced."""
        if self._resume is None:
            return
        resume, self._resume = self._resume, None
        mpath = self.path / MANIFEST
        with self.locks.manifest_lock():
            manifest = json.loads(read_text(mpath))
            manifest.setdefault("resumes", []).append(resume)
            write_whole(mpath, _dumps(manifest))
