"""The row schema of episodes.csv, how a row is written as one line, and how a file is read.

Guarantees:
- A cell never holds a line break (one row is one line), so a torn write is always a line
  without its final newline: the store moves it aside, readers never count it.
- Columns are only ever appended: a file written before a column existed holds rows that are a
  prefix of today's (``SCHEMAS``); readers fill the missing trailing fields with "", and a run
  that resumes such a file first gives it today's header (``Store.upgrade``; its rows' bytes
  stay as they are).
- Rows are never rewritten. A key normally has one row; ``--retry-errors`` appends a newer row
  for a key whose row is an error, and readers take the latest row per key (an ok row is never
  superseded by an error row, whatever order the files are read in).
"""

from __future__ import annotations

import collections
import csv
import io
import re
from pathlib import Path

from bench.core.errors import BenchError

COLUMNS = [
    "episode_key", "policy", "suite", "task_suite", "task_id", "task_name", "instruction",
    "dimension", "variant", "level", "fidelity", "init_state", "seed", "success", "status",
    "error", "steps", "wall_s", "policy_s", "attempt",
    # beyond the required set
    "scene_key", "difficulty", "flags", "protocol", "max_steps", "worker", "finished_at", "rss_mb",
    # how the episode ended and how much of its BDDL goal held (after 0.4.0)
    "end_reason", "goal_final", "goal_best", "goal_held",
]
#: the column counts every version of the harness wrote, oldest first: each a prefix of COLUMNS
SCHEMAS = (28, len(COLUMNS))
CSV_NAME = "episodes.csv"
MANIFEST = "manifest.json"
POLICY = "policy.json"  # what the policy said it was (bench.core.provenance.policy_identity)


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
    header = list(reader.fieldnames)
    # a row an older version wrote holds that version's columns: a prefix of the header
    ours = header == COLUMNS[:len(header)]
    shorter = {n for n in SCHEMAS if n < len(header)} if ours else set()
    rows = []
    for i, r in enumerate(reader, start=2):
        if None in r or any(v is None for v in r.values()):
            n = len(header) - sum(v is None for v in r.values()) if None not in r else -1
            if n not in shorter:
                raise BenchError(f"{path}:{i} has the wrong number of fields; the file is "
                                 "corrupt. Move the bad line aside and run again")
            r = {k: ("" if v is None else v) for k, v in r.items()}
        bad = _bad_field(r)
        if bad:
            raise BenchError(f"{path}:{i} has {bad}; the file is corrupt or edited. Move the bad "
                             "line aside and run again")
        rows.append(r)
    if ours and len(header) < len(COLUMNS):  # an older file: today's columns, empty
        for r in rows:
            for c in COLUMNS[len(header):]:
                r.setdefault(c, "")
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
