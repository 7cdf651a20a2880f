"""A report row per policy and configuration: the labels of loaded runs, and the numbers a run
with no row yet will join.

Runs of one policy name whose manifests differ in what changes results (policy config, protocol,
step limits, image size, versions, renderer) are reported as separate rows, labelled by what
differs. A run is read through its ``rows``, ``manifest``, ``config`` and ``identity()``
(bench.reporting.load.Run).
"""

from __future__ import annotations

import collections
import json
from typing import TYPE_CHECKING

from bench.reporting.aggregate import LIBERO_FULL, PLUS_COLS

if TYPE_CHECKING:
    from bench.reporting.load import Run

#: identity keys that only LIBERO-Plus runs have
PLUS_ONLY = ("prompt_source", "liberoplus_noise", "liberoplus_assets", "classification")


def _short(v, whole: bool = False, field: str = "") -> str:
    """A value for a label: a path by its file name, the GL implementation by its renderer
    ("llvmpipe (LLVM 15.0.6, 256 bits)", "NVIDIA H100 ..."); with ``whole``, the whole value's
    tail. Never a "|", which would split a markdown table's cell."""
    s = v if isinstance(v, str) else json.dumps(v, sort_keys=True, separators=(",", ":"))
    if isinstance(v, str) and not whole:
        parts = s.split(" | ")
        s = parts[1] if field == "versions.gl" and len(parts) == 3 else s.rsplit("/", 1)[-1]
    s = s.replace("|", "/")
    return s if len(s) <= 40 else "..." + s[-37:]


def flat(ident: dict) -> dict:
    """The identity with the policy's config spread out (``chunk=10`` reads better in a label
    than ``policy_config={...}``); a config key that the run's own config also has
    (``--policy-arg wait_steps=30`` beside the protocol's wait_steps) keeps its prefix, so
    neither hides the other."""
    out = dict(ident)
    pc = out.pop("policy_config", None)
    if not isinstance(pc, dict):
        return ident
    for k2, v2 in pc.items():
        out[f"policy_config.{k2}" if k2 in out else k2] = v2
    return out


def _dump(v) -> str:
    return json.dumps(v, sort_keys=True, default=str)


def _differing(common: list[str], known: list[dict]) -> list[str]:
    """The identity fields whose values differ between the known configurations; a LIBERO-Plus
    option differs only between LIBERO-Plus runs."""
    return [f for f in common if len({_dump(fl.get(f)) for fl in known
                                      if f in fl or f not in PLUS_ONLY}) > 1]


def _name(pol: str, fl: dict | None, n_groups: int, differ: list[str], known: list[dict]) -> str:
    """The label of one configuration: the policy name, plus each differing field's value (its
    whole tail where the short forms of two values would read the same)."""
    if n_groups == 1:
        return pol
    if fl is None:
        return f"{pol} (no manifest)"
    parts = []
    for f in differ:
        if f in PLUS_ONLY and f not in fl:
            continue  # a LIBERO suite's run: the option does not apply
        vals = [o for o in known if f in o or f not in PLUS_ONLY]
        short = {_short(o.get(f), field=f) for o in vals}
        whole = len(short) < len({json.dumps(o.get(f), default=str) for o in vals})
        parts.append(f"{f}={_short(fl.get(f), whole, f)}")
    return f"{pol} ({', '.join(parts)})" if parts else pol


def _label_policy(pol: str, members: list[tuple[Run, dict | None]]) -> None:
    """Label the rows of ``pol`` in its runs, one label per configuration."""
    common = sorted({f for _, fl in members if fl is not None for f in fl})

    def key(fl):
        return None if fl is None else json.dumps({f: fl.get(f) for f in common},
                                                  sort_keys=True, default=str)

    groups = {key(fl): fl for _, fl in members}
    known = [fl for k, fl in groups.items() if k is not None]
    differ = _differing(common, known)
    names: dict[str | None, str] = {}
    taken: set[tuple[str, bool | None]] = set()  # (name, whether of LIBERO-Plus runs)
    for i, (k, fl) in enumerate(sorted(groups.items(), key=lambda kv: str(kv[0]))):
        plus = None if fl is None else any(f in fl for f in PLUS_ONLY)
        name = _name(pol, fl, len(groups), differ, known)
        # one name may cover a LIBERO suite's run and a LIBERO-Plus run (their rows fill
        # different tables and never share a scene); within one kind, names are unique
        if (name, plus) in taken:
            name = f"{name} #{i + 1}"
        taken.add((name, plus))
        names[k] = name
    for run, fl in members:
        for r in run.rows:
            if r["policy"] == pol:
                r["_label"] = names[key(fl)]


def assign_labels(runs: list[Run]) -> None:
    """Set row["_label"]: the policy name, plus what differs where one name covers several
    result-changing configurations. A version or file fingerprint that one run records and
    another does not (an older harness, a lost policy.json) counts as a difference: what cannot
    be shown to be the same is not pooled."""
    by_policy: dict[str, list[tuple[Run, dict | None]]] = collections.defaultdict(list)
    for run in runs:
        ident = run.identity()
        for pol in {r["policy"] for r in run.rows}:
            by_policy[pol].append((run, None if ident is None else flat(ident)))
    for pol, members in by_policy.items():
        _label_policy(pol, members)


def _late(field: str) -> bool:
    """An identity field a run writes once its first worker is up: the GL implementation it
    renders with, and policy.json's files and server metadata."""
    return field in ("versions.gl", "server") or field.startswith("versions.file.")


def _joins(run: Run) -> tuple[str, list[str]] | None:
    """The table and columns a run's rows will fill (None: neither LIBERO nor LIBERO-Plus)."""
    cfg = run.config
    suite = cfg.get("suite")
    if suite in LIBERO_FULL:
        return "LIBERO", [suite]
    if suite == "libero_plus":
        dims = str((cfg.get("extra") or {}).get("dimensions") or "")
        return "LIBERO-Plus", [d.strip() for d in dims.split(",") if d.strip()] or list(PLUS_COLS)
    return None


def pending(runs: list[Run]) -> list[tuple[str, str, list[str]]]:
    """(label, table, columns) that a run with no row yet will add to: a run of one policy and
    configuration that has not written its first row (seed 43's sweep, started beside seed 42's
    finished one) leaves every number it will join provisional, not final."""
    out = []
    labelled = [(o, flat(o.identity())) for o in runs if o.rows and o.manifest is not None]
    for run in runs:
        if run.rows or run.manifest is None or run.config.get("perturb"):
            continue
        # the identity the labels are made of, protocol defaults filled in; what a run records
        # only once a worker is up (its GL, the policy's files) it may lack, nothing else
        mine = flat(run.identity())
        labels = {o.rows[0]["_label"] for o, fl in labelled
                  if all(f in fl and fl[f] == v for f, v in mine.items())
                  and all(_late(f) for f in set(fl) - set(mine))}
        where = _joins(run)
        if where is not None:
            out += [(label, *where) for label in sorted(labels)]
    return out
