"""Paired comparison of two policies on identical scenes (rows matched on ``scene_key``)."""

from __future__ import annotations

import collections

from bench import stats
from bench.errors import BenchError


def group_of(row: dict) -> str:
    if row["suite"] == "libero_plus":
        return row["dimension"]
    if row["dimension"] == "clean":
        return row["task_suite"]
    return f"{row['dimension']} L{row['level']}" if row.get("level") else row["dimension"]


def pairs(rows: list[dict], a: str, b: str) -> dict[str, list[tuple[int, int]]]:
    by = {a: {}, b: {}}
    for r in rows:
        if r["policy"] in by and r["status"] == "ok":
            by[r["policy"]][r["scene_key"]] = r
    for p in (a, b):
        if not by[p]:
            have = sorted({r["policy"] for r in rows})
            raise BenchError(f"--compare: no ok rows for policy {p!r}; policies here: {', '.join(have)}")
    out: dict[str, list] = collections.defaultdict(list)
    for key in sorted(set(by[a]) & set(by[b])):
        ra, rb = by[a][key], by[b][key]
        out[group_of(ra)].append((int(ra["success"]), int(rb["success"])))
    if not out:
        raise BenchError(f"--compare: {a} and {b} share no episodes (same suite, seeds and "
                         "variants are needed)")
    return out


def compare_md(rows: list[dict], a: str, b: str) -> str:
    ps = pairs(rows, a, b)
    lines = [f"### Paired comparison: {a} - {b} (same scenes, same seeds)",
             f"| group | pairs | {a} (%) | {b} (%) | diff (pp) | 95% CI (paired bootstrap) | "
             f"McNemar p | {a} wins | {b} wins |", "|---|---|---|---|---|---|---|---|---|"]
    allp = []
    for g in sorted(ps) + ["all"]:
        pr = allp if g == "all" else ps[g]
        if g != "all":
            allp.extend(pr)
        xa, xb = [x for x, _ in pr], [y for _, y in pr]
        d, lo, hi = stats.paired_bootstrap(xa, xb)
        wa = sum(1 for x, y in pr if x > y)
        wb = sum(1 for x, y in pr if y > x)
        lines.append(f"| {g} | {len(pr)} | {100 * stats.mean(xa):.1f} | {100 * stats.mean(xb):.1f}"
                     f" | {100 * d:+.1f} | [{100 * lo:+.1f}, {100 * hi:+.1f}] | "
                     f"{stats.mcnemar_p(wb, wa):.3g} | {wa} | {wb} |")
    return "\n".join(lines) + "\n"
