"""Paired comparison of two policies on identical scenes (rows matched on ``scene_key``)."""

from __future__ import annotations

import collections

from bench.core.errors import BenchError
from bench.reporting import stats
from bench.reporting.aggregate import LIBERO_COLS, PARTIAL, PLUS_COLS, label_of
from bench.reporting.aggregate import table_column as group_of

#: the groups whose unweighted mean is a report's Avg.: LIBERO's four suites (LIBERO-90 is shown
#: after Avg., not in it) and LIBERO-Plus's seven dimensions
AVERAGED = {"LIBERO": LIBERO_COLS, "LIBERO-Plus": PLUS_COLS}


def resolve(rows: list[dict], name: str) -> str:
    """A report label, or a policy name that covers exactly one label."""
    labels = sorted({label_of(r) for r in rows})
    if name in labels:
        return name
    matches = sorted({label_of(r) for r in rows if r["policy"] == name})
    if len(matches) == 1:
        return matches[0]
    if matches:
        raise BenchError(f"--compare: {name!r} covers several configurations here "
                         f"({'; '.join(matches)}); pass one of these labels")
    raise BenchError(f"--compare: no ok rows for policy {name!r}; policies here: "
                     f"{', '.join(labels)}")


def scene_of(row: dict) -> tuple:
    """The scene a row ran, whatever its seed: its seeds' pairs are resampled together. From
    what the plan set (a LIBERO-Plus variant is its task_name), not from ``variant`` or
    ``instruction``, which hold what a transform realised, drawn per seed."""
    return tuple(row.get(k) for k in ("suite", "task_suite", "task_id", "task_name", "dimension",
                                      "init_state", "fidelity"))


def paired(rows: list[dict], a: str, b: str, waiting=()):
    """The pairs per group, and per group the scenes left out (a row on one side only, or an
    error row on either) and whether the group is provisional (a run behind it has not
    finished, or has no row yet: ``waiting``, bench.reporting.labels.pending; or an error row may
    still be retried into a result); and the pairs whose two episodes ran under different conditions
    (protocol, step limit), by the two conditions."""
    a, b = resolve(rows, a), resolve(rows, b)
    if a == b:
        raise BenchError(f"--compare: both sides are {a}; name two different policies (or "
                         "labels)")
    by = {a: {}, b: {}}
    seen: dict[str, dict] = {a: {}, b: {}}
    for r in rows:
        if label_of(r) in by:
            key = r.get("scene_key") or r["episode_key"]  # rows without one pair with none
            seen[label_of(r)][key] = r
            if r["status"] == "ok":
                by[label_of(r)][key] = r
    for p in (a, b):
        if not by[p]:
            raise BenchError(f"--compare: no ok rows for policy {p!r}")
    out: dict[str, list] = collections.defaultdict(list)
    excluded: collections.Counter = collections.Counter()
    provisional: set = set()
    unlike: collections.Counter = collections.Counter()
    for key in sorted(set(seen[a]) | set(seen[b])):
        ra, rb = by[a].get(key), by[b].get(key)
        g = group_of(seen[a].get(key) or seen[b][key])
        if ra is None or rb is None:
            excluded[g] += 1
            if any(r is not None and r["status"] != "ok" for r in (seen[a].get(key),
                                                                 seen[b].get(key))):
                provisional.add(g)
            continue
        out[g].append((int(ra["success"]), int(rb["success"]), scene_of(ra), int(ra["seed"])))
        ca, cb = (tuple(r.get(k) or "" for k in ("protocol", "max_steps")) for r in (ra, rb))
        if ca != cb:
            unlike[(ca, cb)] += 1
        if any(r.get("_run") is None or r["_run"].complete is not True for r in (ra, rb)):
            provisional.add(g)
    provisional |= {(table, c) for label, table, cols in waiting if label in (a, b)
                    for c in cols}
    if not out:
        raise BenchError(f"--compare: {a} and {b} share no episodes (same suite, seeds and "
                         "variants are needed)")
    return out, excluded, provisional, unlike


def comparison(rows: list[dict], a: str, b: str, waiting=()) -> dict:
    """The paired comparison's numbers, one dict per line of its table (``comparison_md`` prints
    them, the HTML report plots them): ``kind`` "group", "pooled" (all pairs) or "mean" (a
    benchmark's unweighted mean over its Avg.'s groups); ``rate_a``, ``rate_b``, ``diff`` and
    its 95% bootstrap interval ``low``-``high`` as fractions; ``one_scene`` where no group has
    two scenes to resample (no interval to give); ``p`` and the wins None on a mean line."""
    ps, excluded, provisional, unlike = paired(rows, a, b, waiting)
    a, b = resolve(rows, a), resolve(rows, b)
    lines = []
    allp = []
    for g in sorted(ps) + ["all (pooled)"]:
        pr = allp if g == "all (pooled)" else ps[g]
        if g == "all (pooled)":
            out = sum(excluded.values())
            mark = PARTIAL if provisional else ""
            table, column = "", g
        else:
            allp.extend(pr)
            out, mark = excluded[g], PARTIAL if g in provisional else ""
            table, column = g
            g = g[1] if len({t for t, _ in ps}) == 1 else f"{g[0]}: {g[1]}"
        xa, xb = [p[0] for p in pr], [p[1] for p in pr]
        # a group's rates average its seeds, as the report's cells do; all (pooled) pools them,
        # as the report's Pooled column does
        seeds = None if pr is allp else [p[3] for p in pr]
        d, lo, hi = stats.paired_bootstrap(xa, xb, clusters=[p[2] for p in pr], seeds=seeds)
        wa = sum(1 for p in pr if p[0] > p[1])
        wb = sum(1 for p in pr if p[1] > p[0])
        lines.append({"kind": "pooled" if pr is allp else "group", "group": g, "table": table,
                      "column": column, "mark": mark, "pairs": len(pr), "left_out": out,
                      "rate_a": stats.seed_mean(xa, seeds), "rate_b": stats.seed_mean(xb, seeds),
                      "diff": d, "low": lo, "high": hi,
                      "one_scene": len({p[2] for p in pr}) < 2,
                      "p": stats.mcnemar_p(wb, wa), "wins_a": wa, "wins_b": wb})
    for table, cols in AVERAGED.items():  # one mean per benchmark, over its Avg.'s columns
        groups = [ps[(table, c)] for c in cols if (table, c) in ps]
        if len(groups) < 2:
            continue
        d, lo, hi = stats.stratified_bootstrap(groups)
        ma, mb = (stats.mean(stats.seed_mean([p[i] for p in g], [p[3] for p in g])
                             for g in groups) for i in (0, 1))
        n = sum(map(len, groups))
        out = sum(excluded[(table, c)] for c in cols if (table, c) in ps)
        mark = PARTIAL if any((table, c) in provisional for c in cols if (table, c) in ps) else ""
        lines.append({"kind": "mean", "group": f"{table}: mean over the {len(groups)} groups "
                      "(unweighted, as Avg.)", "table": table, "column": "Avg.", "mark": mark,
                      "pairs": n, "left_out": out, "rate_a": ma, "rate_b": mb, "diff": d,
                      "low": lo, "high": hi,
                      "one_scene": all(len({p[2] for p in g}) < 2 for g in groups),
                      "p": None, "wins_a": None, "wins_b": None})
    return {"a": a, "b": b, "lines": lines, "pairs": ps, "excluded": excluded,
            "provisional": provisional, "unlike": unlike}


def _interval_md(line: dict) -> str:
    """The bootstrap interval, or "-" where no group has two scenes to resample: every
    resample is then the estimate, and a zero-width interval would read as certainty."""
    if line["one_scene"]:
        return "- (one scene)"
    return f"[{100 * line['low']:+.2f}, {100 * line['high']:+.2f}]"


def compare_md(rows: list[dict], a: str, b: str, waiting=()) -> str:
    return comparison_md(comparison(rows, a, b, waiting))


def comparison_md(c: dict) -> str:
    """The paired comparison's table and notes (``comparison``'s numbers)."""
    a, b, ps, excluded, unlike = c["a"], c["b"], c["pairs"], c["excluded"], c["unlike"]
    provisional = c["provisional"]
    lines = [f"### Paired comparison: {a} - {b} (same scenes, same seeds)"]
    unlike = {k: n for k, n in unlike.items() if all(k[0]) and all(k[1])}  # both recorded
    if unlike:  # a pair is then the same scene, not the same episode
        lines.append(f"**{sum(unlike.values())} of {sum(map(len, ps.values()))} pairs ran under "
                     "different conditions**: " + "; ".join(
                         f"{n} with {a} at protocol {pa}, {ma} steps and {b} at {pb}, {mb} "
                         "steps"
                         for ((pa, ma), (pb, mb)), n in sorted(unlike.items())) +
                     ". Their difference includes the protocol's, not only the policies'.\n")
    lines.append(f"| group | pairs | left out | {a} (%) | {b} (%) | diff (pp) | 95% CI "
                 f"(paired bootstrap) | McNemar p | {a} wins | {b} wins |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for ln in c["lines"]:
        if ln["kind"] == "mean":
            lines.append(f"| {ln['group']}{ln['mark']} | {ln['pairs']} | {ln['left_out']} | "
                         f"{100 * ln['rate_a']:.2f} | {100 * ln['rate_b']:.2f} | "
                         f"{100 * ln['diff']:+.2f} | {_interval_md(ln)} (resampled within "
                         "groups) | - | - | - |")
        else:
            lines.append(f"| {ln['group']}{ln['mark']} | {ln['pairs']} | {ln['left_out']} | "
                         f"{100 * ln['rate_a']:.2f} | {100 * ln['rate_b']:.2f} | "
                         f"{100 * ln['diff']:+.2f} | {_interval_md(ln)} | {ln['p']:.3g} | "
                         f"{ln['wins_a']} | {ln['wins_b']} |")
    lines.append("\nA group's rates and difference are means over seeds of each seed's paired "
                 "rate, as the report's cells average seeds (the pooled rate where every seed "
                 "has the same pairs); all (pooled) pools every pair. Intervals resample scenes, "
                 "a scene's seeds together (they are not independent draws); McNemar's p counts "
                 "each pair as independent.")
    lines.append("Left out: scenes with an ok row on one side only (not run by the other, or "
                 "an error row there); they are in no pair.")
    unpaired = sorted(g for g in excluded if g not in ps)
    if unpaired:  # counted in all (pooled)'s left out, and in no group row
        lines.append("Groups with no pair at all: " + ", ".join(
            f"{g[0]}: {g[1]} ({excluded[g]} scenes)" for g in unpaired) + ".")
    if provisional:
        lines.append(f"{PARTIAL} a run behind the group has not finished (or a run of the same "
                     "policy and config has no row yet), or an error row left a scene out that "
                     "`--retry-errors` may still run: provisional, not a final comparison.")
    return "\n".join(lines) + "\n"
