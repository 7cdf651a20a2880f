"""The report as records, one per number (``--format json`` / ``--format csv``): the tables',
then ``--by``'s groups and the failure breakdown.

The csv is made to be opened in a spreadsheet, so a text cell that a spreadsheet would run as a
formula (it starts with ``=``, ``+``, ``-``, ``@``, a tab or a carriage return: OWASP's CSV
injection rule) gets a leading ``'``; a policy name comes from whatever run dir is reported,
not only this harness's own. Numbers are never changed, a negative one included.
"""

from __future__ import annotations

import csv
import io
import json
import re

from bench.reporting.aggregate import GROUP_FIELDS, Table, rate_of, reason_columns

RECORD_FIELDS = ["table", "policy", "column", "seed", "successes", "episodes", "rate", "errors",
                 "substitutes", "final", "subset", "rate_errors_failed", "rate_errors_succeeded"]

#: the first characters with which a spreadsheet reads a cell as a formula
FORMULA_START = ("=", "+", "-", "@", "\t", "\r")
_NUMBER = re.compile(r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?")


def _bound_fields(b) -> dict:
    """The rate with the error rows all failures / all successes (errors_md)."""
    return {} if b is None else {"rate_errors_failed": b[0], "rate_errors_succeeded": b[1]}


def _seed_records(t: Table, pol: str, col: str, fin: bool, sub) -> list[dict]:
    """A cell's records: one per seed (a seed of only error rows: 0 episodes), then its mean."""
    recs = []
    ok, err = t.counts[pol].get(col, {}), t.err_seed[pol].get(col, {})
    for seed in sorted(set(ok) | set(err)):
        k, n = ok.get(seed, (0, 0))
        recs.append({"table": t.title, "policy": pol, "column": col, "seed": seed,
                     "successes": k, "episodes": n, "rate": k / n if n else None,
                     "errors": err.get(seed, 0), "final": fin, "subset": sub})
    recs.append({"table": t.title, "policy": pol, "column": col, "seed": "mean",
                 "rate": t.cell(pol, col), "errors": t.errors[pol][col],
                 "substitutes": t.substitutes[pol][col], "final": fin, "subset": sub,
                 **_bound_fields(t.bounds(pol, col) if t.errors[pol][col] else None)})
    return recs


def _row_records(t: Table, pol: str, over) -> list[dict]:
    """A row's numbers over its averaged columns: Avg., and LIBERO-Plus's Pooled."""
    recs = []
    if t.average:
        recs.append({"table": t.title, "policy": pol, "column": "Avg.", "seed": "mean",
                     "rate": t.avg(pol), "final": t.final(pol), "subset": over,
                     **_bound_fields(t.bounds(pol) if any(
                         t.errors[pol][c] for c in t.columns) else None)})
    if t.title.startswith("LIBERO-Plus"):
        k, n = t.pooled(pol)
        recs.append({"table": t.title, "policy": pol, "column": "Pooled", "seed": "all",
                     "successes": k, "episodes": n, "rate": k / n if n else None,
                     "final": t.final(pol), "subset": over})
    return recs


def as_records(tables: list[Table]) -> list[dict]:
    """One record per (table, policy, column, seed), per column mean and per row Avg.;
    ``final`` is False where a run behind the number has not finished (or a column is missing
    from an Avg.); ``subset`` is True where a seed ran fewer episodes than the protocol's
    (LIBERO and LIBERO-Plus tables; empty elsewhere). A seed of only error rows has a record
    of 0 episodes and its errors."""
    recs = []
    for t in tables:
        for pol in t.policies():
            sub = {c: t.subset(pol, c) if t.full and t.seen[pol].get(c) else None
                   for c in t.shown()}
            for col in t.shown():
                recs += _seed_records(t, pol, col, not t.provisional(pol, col), sub[col])
            over = any(sub[c] for c in t.columns) if t.full and any(
                sub[c] is not None for c in t.columns) else None
            recs += _row_records(t, pol, over)
    return recs


def group_records(t: Table, by: str) -> list[dict]:
    """``--by``'s records: per (policy, group) one record per seed and one of their mean, as a
    column's (table "<benchmark> per <by>", column the dimension, the group's fields beside);
    the mean's also carries the pooled successes / episodes and their Wilson 95% interval."""
    fields = GROUP_FIELDS[by]
    recs = []
    for pol in t.policies():
        for key in t.columns:
            if not (t.counts[pol].get(key) or t.errors[pol][key]):
                continue
            info = dict(zip(fields, key))
            for rec in _seed_records(t, pol, key, not t.provisional(pol, key), None):
                rec.update(table=f"{info['benchmark']} per {by}", column=info["dimension"],
                           **info)
                if rec["seed"] == "mean":
                    r = rate_of(t, pol, key)
                    rec.update(successes=r.successes, episodes=r.episodes, ci_low=r.low,
                               ci_high=r.high, interval="wilson")
                recs.append(rec)
    return recs


def failure_records(fb: dict) -> list[dict]:
    """The failure breakdown's records (aggregate.failure_breakdown), one per (policy,
    benchmark, column): ok episodes, failures by end reason, goal progress, error rows."""
    reasons = reason_columns(fb.values())
    return [{"table": "Failure breakdown", "policy": pol, "column": col, "seed": "all",
             "benchmark": bench, "episodes": f.episodes, "failures": f.failures,
             **{f"end_reason.{r}": f.reasons[r] for r in reasons},
             "goal_recorded": len(f.bests), "goal_final_mean": f.mean_final,
             "goal_best_mean": f.mean_best, "never_started": f.never_started,
             "partial": f.partial, "near_miss": f.near_misses, "errors": f.error_rows}
            for (pol, bench, col), f in fb.items()]


def to_json(tables: list[Table], extra: list[dict] = ()) -> str:
    """The tables' records, then ``extra`` (--by's groups, the failure breakdown)."""
    return json.dumps(as_records(tables) + list(extra), indent=1)


def spreadsheet_safe(v):
    """``v``, or a text that a spreadsheet would run as a formula with a ``'`` before it (a
    text that is a plain number, "-0.05", reads as that number and is left alone)."""
    if isinstance(v, str) and v.startswith(FORMULA_START) and not _NUMBER.fullmatch(v):
        return "'" + v
    return v


def to_csv(tables: list[Table], extra: list[dict] = ()) -> str:
    """The records as csv: RECORD_FIELDS, then the fields ``extra``'s records add, in the order
    they first appear."""
    recs = as_records(tables) + list(extra)
    fields = list(RECORD_FIELDS)
    for rec in recs:
        fields += [k for k in rec if k not in fields]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fields, lineterminator="\n")
    w.writeheader()
    w.writerows({k: spreadsheet_safe(v) for k, v in rec.items()} for rec in recs)
    return buf.getvalue()
