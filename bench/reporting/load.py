"""Reading run dirs: every episodes*.csv under the paths, one Run per directory.

The files of one directory are one run (shards included), whose manifest says how many episodes
it planned. A run's rows are its latest row per episode key, each row carrying its ``_run`` and
(bench.reporting.labels) its ``_label``. One episode key in two runs of the same label would be
counted twice: that is refused.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import sys
from pathlib import Path

from bench.core.errors import BenchError
from bench.core.vocab import PROTOCOLS
from bench.execution.rundir import MANIFEST, POLICY, latest_by_key, read_rows, repeated_ok
from bench.core.vocab import PLUS_RUN_SUITES
from bench.reporting.labels import assign_labels

#: manifest config fields that change a policy's results (with LIBERO-Plus's prompt source and
#: whether upstream assets were used); runs differing in them never pool
IDENTITY_KEYS = ("policy", "policy_config", "protocol", "max_steps", "wait_steps", "replan_steps",
                 "image_size")


@dataclasses.dataclass
class Run:
    """One run dir: its manifest (None if absent) and its latest row per episode key."""

    path: Path
    manifest: dict | None
    rows: list[dict]

    @property
    def config(self) -> dict:
        return (self.manifest or {}).get("config") or {}

    @property
    def planned(self) -> int | None:
        n = (self.manifest or {}).get("n_planned")
        return int(n) if isinstance(n, int) else None

    @property
    def complete(self) -> bool | None:
        """True when every planned episode has a row; None when there is no manifest."""
        return None if self.planned is None else len(self.rows) >= self.planned

    @property
    def errors(self) -> int:
        return sum(1 for r in self.rows if r["status"] != "ok")

    def identity(self) -> dict | None:
        """What changes the run's results, protocol defaults filled in (runs whose identities
        differ are reported apart); None without a manifest, whose run cannot say."""
        if self.manifest is None:
            return None
        c = _with_protocol_defaults(self.config)
        extra = c.get("extra") or {}
        pol = _read_json(self.path / POLICY)
        server = pol.get("server")
        return {**{k: c.get(k) for k in IDENTITY_KEYS},
                # a remote policy: the metadata frame of the server behind the URL
                **({"server": server} if server is not None else {}),
                # LIBERO-Plus's own options (upstream's difficulty levels set the substitute
                # transforms' level, else 3): a LIBERO suite's run has none of them
                # (a key absent from an older run's config means what that version ran)
                **({"prompt_source": extra.get("prompt_source", "clean"),
                    "liberoplus_noise": extra.get("liberoplus_noise", "paper"),
                    "liberoplus_assets": bool(extra.get("liberoplus_assets")),
                    "classification": bool(extra.get("classification"))}
                   if c.get("suite") in PLUS_RUN_SUITES else {}),
                **{f"versions.{k}": v for k, v in (self.manifest.get("fingerprint") or {}).items()},
                # the files the policy loaded (policy.json): a retrained checkpoint at one path
                **{f"versions.file.{k}": v.get("sha256_ends") for k, v in
                   (pol.get("files") or {}).items()
                   if isinstance(v, dict)}}


def _with_protocol_defaults(config: dict) -> dict:
    """The config with its protocol's defaults, spelled out or not, made one config: the wait
    and replan steps filled in, a step limit equal to the protocol's dropped."""
    c = dict(config)
    proto = PROTOCOLS.get(c.get("protocol"))
    if proto is not None:
        for k in ("wait_steps", "replan_steps"):
            c[k] = getattr(proto, k) if c.get(k) is None else c[k]
        if c.get("max_steps") is not None and c.get("suite") in proto.max_steps and \
                c["max_steps"] == proto.max_steps[c["suite"]]:
            c["max_steps"] = None
    return c


def _note(msg: str) -> None:
    print(msg, file=sys.stderr)


def _read_json(path: Path) -> dict:
    """A small JSON sidecar, or {} when it is absent or unreadable (it only refines labels)."""
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


def _read_manifest(path: Path) -> dict | None:
    mpath = path / MANIFEST
    if not mpath.is_file():
        return None
    try:
        m = json.loads(mpath.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise BenchError(f"{mpath} is corrupt (not JSON); restore it or report the episodes.csv "
                         "file alone") from None
    except OSError as e:
        raise BenchError(f"{mpath} cannot be read ({e.strerror}); give this user read access or "
                         "leave the run dir out") from None
    cfg = m.get("config") if isinstance(m, dict) else None
    if not isinstance(cfg, dict) or not isinstance(m.get("fingerprint", {}), dict) \
            or not _config_shape_ok(cfg):
        raise BenchError(f"{mpath} is not a manifest written by `bench run` (edited by hand?); "
                         "restore it or report the episodes.csv file alone")
    return m


def _config_shape_ok(cfg: dict) -> bool:
    """The config fields the report reads have the types `bench run` writes."""
    def kind(k, *types):
        return cfg.get(k) is None or isinstance(cfg.get(k), types)
    perturb = cfg.get("perturb") or []
    return (kind("seeds", list) and all(type(s) is int for s in cfg.get("seeds") or [])
            and all(kind(k, str) for k in ("protocol", "suite", "policy"))
            and all(kind(k, int) for k in ("max_steps", "wait_steps", "replan_steps"))
            and kind("extra", dict) and isinstance(perturb, list)
            and all(isinstance(p, list) and len(p) == 2 and isinstance(p[0], str)
                    and isinstance(p[1], dict) for p in perturb))


def _unreadable(e: OSError):
    raise BenchError(f"{e.filename} cannot be read ({e.strerror}); give this user read access "
                     "or leave it out of the report (pass the run dirs themselves)")


def _episode_files(paths) -> list[Path]:
    """Every episodes*.csv the paths name or hold; an attempts.csv, a missing path or a folder
    that cannot be read is an error, not skipped (a number would silently lose its rows)."""
    files = []
    for p in map(Path, paths):
        try:
            p.stat()
        except PermissionError as e:
            _unreadable(e)
        except OSError:
            pass
        if p.is_file():
            if not (p.name.startswith("episodes") and p.suffix == ".csv"):
                raise BenchError(f"{p} is not an episodes file (episodes*.csv: attempts.csv holds "
                                 "retried attempts, not results); pass its run dir or the "
                                 "episodes.csv beside it")
            files.append(p)
        elif p.is_dir():  # os.walk, not rglob: a folder it cannot read is an error, not skipped
            files.extend(sorted(Path(d) / f for d, _, names in os.walk(p, onerror=_unreadable)
                                for f in names if f.startswith("episodes") and
                                f.endswith(".csv")))
        else:
            raise BenchError(f"{p} does not exist; pass a run dir or a folder of run dirs")
    if not files:
        raise BenchError(f"no episodes.csv under {', '.join(map(str, paths))}; run `bench run` "
                         "first")
    return files


def _by_dir(files: list[Path]) -> dict[Path, list[Path]]:
    """The files per run dir, each once (a run dir and its episodes.csv may both be named)."""
    by_dir: dict[Path, list[Path]] = {}
    for f in files:
        by_dir.setdefault(f.resolve().parent, [])
        if f.resolve() not in by_dir[f.resolve().parent]:
            by_dir[f.resolve().parent].append(f.resolve())
    return by_dir


def _check_repeats(d: Path, fs: list[Path], rows: list[dict]) -> None:
    """More than one ok row for an episode: `bench run` writes one, so these come from merged or
    edited files: copies of one outcome change nothing, two outcomes cannot both be the result."""
    twice = repeated_ok(rows)
    if not twice:
        return
    outcome = collections.defaultdict(set)
    for r in rows:
        if r["status"] == "ok" and r["episode_key"] in twice:
            outcome[r["episode_key"]].add((r["success"], r["steps"]))
    clash = [k for k in twice if len(outcome[k]) > 1]
    if clash:
        raise BenchError(
            f"{d} holds ok rows of different outcomes for {len(clash)} episode(s) "
            f"(first: {clash[0]}, in {', '.join(f.name for f in fs)}): its files were "
            "merged or edited, and which outcome is the result cannot be told; keep one "
            "file per run (move the merged copy aside), or rerun those episodes")
    _note(f"warning: {d} holds more than one ok row for {len(twice)} episode(s) (first: "
          f"{twice[0]}), each a copy of one outcome: counted once. `bench run` writes "
          "one per episode, so its files were merged or copied")


def _read_run(d: Path, fs: list[Path]) -> Run:
    rows = []
    for f in fs:
        rows.extend(read_rows(f, log=_note))
    _check_repeats(d, fs, rows)
    run = Run(d, _read_manifest(d), list(latest_by_key(rows).values()))
    for r in run.rows:
        r["_run"] = run
    return run


def _refuse_double_counting(runs: list[Run]) -> None:
    """One label, one row per scene: a scene in two run dirs under one label would be counted
    twice (the same run copied, or two runs whose configs the report cannot tell apart, such as
    two without a manifest)."""
    seen: dict[tuple[str, str], Path] = {}
    seen_ep: set[tuple[str, str]] = set()
    for run in runs:
        for r in run.rows:
            k = (r["_label"], r.get("scene_key") or r["episode_key"])
            if k in seen and seen[k] != run.path:
                what = "the same run twice" if (r["_label"], r["episode_key"]) in seen_ep else \
                    "two runs the report cannot tell apart"
                raise BenchError(
                    f"episode {r['episode_key']} (scene {k[1]}) of {r['_label']} is in two run "
                    f"dirs, {seen[k]} and {run.path}: {what} would be counted twice; report one "
                    "of them (move the other aside)")
            seen[k] = run.path
            seen_ep.add((r["_label"], r["episode_key"]))


def load_runs(paths) -> list[Run]:
    """The runs under the paths, their rows labelled; at least one row, or an error saying why."""
    runs = [_read_run(d, fs) for d, fs in sorted(_by_dir(_episode_files(paths)).items())]
    if not any(run.rows for run in runs):
        raise BenchError(f"no episode rows yet under {', '.join(map(str, paths))} "
                         f"({len(runs)} run dir(s), none with a finished episode)")
    assign_labels(runs)
    _refuse_double_counting(runs)
    return runs


def load(paths) -> list[dict]:
    """Every row the report counts, each with its ``_label`` and ``_run``."""
    return [r for run in load_runs(paths) for r in run.rows]
