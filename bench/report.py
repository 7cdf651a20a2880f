"""Aggregation over episode rows: pure functions, then markdown / csv / json.

Definitions (the DreamWAM paper's):
- a cell's rate for one seed = successes / ok episodes of that seed (error rows are excluded and
  counted separately); the printed cell = the mean of the per-seed rates;
- Avg. = the unweighted mean of the printed cells of the row;
- Pooled (LIBERO-Plus) = all successes / all ok episodes of the row, as LIBERO-Plus's "Total".
"""

from __future__ import annotations

import collections
import csv
import io
import json
from pathlib import Path

from bench import stats
from bench.errors import BenchError
from bench.results import latest_by_key, read_rows
from bench.suites import SUITE_COLUMNS

LIBERO_COLS = ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
PLUS_COLS = ["camera", "robot", "language", "light", "background", "noise", "layout"]
PLUS_NAMES = {"camera": "Cam.", "robot": "Robot", "language": "Lang.", "light": "Light",
              "background": "Bg.", "noise": "Noise", "layout": "Layout"}


def load(paths) -> list[dict]:
    files = []
    for p in map(Path, paths):
        if p.is_file():
            files.append(p)
        elif p.is_dir():
            files.extend(sorted(p.rglob("episodes*.csv")))
        else:
            raise BenchError(f"{p} does not exist; pass a run dir or a folder of run dirs")
    if not files:
        raise BenchError(f"no episodes.csv under {', '.join(map(str, paths))}; run `bench run` first")
    rows = []
    for f in files:
        rows.extend(read_rows(f))
    return list(latest_by_key(rows).values())


class Table:
    """counts[policy][column][seed] = [successes, ok episodes]; errors counted beside."""

    def __init__(self, title: str, columns: list[str], names: dict[str, str], digits: int):
        self.title, self.columns, self.names, self.digits = title, columns, names, digits
        self.counts = collections.defaultdict(
            lambda: collections.defaultdict(lambda: collections.defaultdict(lambda: [0, 0])))
        self.errors = collections.defaultdict(collections.Counter)
        self.substitutes = collections.defaultdict(collections.Counter)

    def add(self, row: dict, column: str, label: str | None = None) -> None:
        pol = label or row["policy"]
        if row.get("fidelity") == "substitute":
            self.substitutes[pol][column] += 1
        if row["status"] != "ok":
            self.errors[pol][column] += 1
            return
        c = self.counts[pol][column][int(row["seed"])]
        c[0] += int(row["success"])
        c[1] += 1

    def cell(self, pol: str, col: str) -> float | None:
        seeds = self.counts[pol].get(col, {})
        rates = [k / n for k, n in seeds.values() if n]
        return stats.mean(rates) if rates else None

    def avg(self, pol: str) -> float | None:
        vals = [self.cell(pol, c) for c in self.columns]
        vals = [v for v in vals if v is not None]
        return stats.mean(vals) if vals else None

    def complete(self, pol: str) -> bool:
        return all(self.cell(pol, c) is not None for c in self.columns)

    def pooled(self, pol: str) -> tuple[int, int]:
        k = n = 0
        for col in self.columns:
            for kk, nn in self.counts[pol].get(col, {}).values():
                k, n = k + kk, n + nn
        return k, n

    def policies(self) -> list[str]:
        return sorted(set(self.counts) | set(self.errors))


def build_tables(rows: list[dict], detail: bool = False) -> list[Table]:
    clean = Table("LIBERO", LIBERO_COLS + ["libero_90"],
                  {**SUITE_COLUMNS}, 1)
    plus = Table("LIBERO-Plus", PLUS_COLS, PLUS_NAMES, 2)
    by_suite = Table("LIBERO-Plus per suite", PLUS_COLS, PLUS_NAMES, 2)
    by_level = Table("LIBERO-Plus per level (difficulty, or layout level)", PLUS_COLS, PLUS_NAMES, 2)
    other = Table("Perturbed (per dimension and level)", [], {}, 1)
    for r in rows:
        if r["suite"] == "libero_plus":
            plus.add(r, r["dimension"])
            by_suite.add(r, r["dimension"], f"{r['policy']} / {r['task_suite']}")
            lvl = f"L{r['level']}" if r.get("level") else "no level"
            by_level.add(r, r["dimension"], f"{r['policy']} / {lvl}")
        elif r["dimension"] == "clean":
            clean.add(r, r["task_suite"])
        else:
            col = f"{r['dimension']} L{r['level']}" if r.get("level") else r["dimension"]
            if col not in other.columns:
                other.columns.append(col)
                other.names[col] = col
            other.add(r, col)
    if not any(clean.counts[p].get("libero_90") for p in clean.counts):
        clean.columns = LIBERO_COLS
    other.columns.sort()
    extra = (by_suite, by_level) if detail else ()
    return [t for t in (clean, plus, *extra, other) if t.policies()]


def _pct(v, digits) -> str:
    return "-" if v is None else f"{100 * v:.{digits}f}"


def markdown(tables: list[Table], detail: bool) -> str:
    out = []
    for t in tables:
        plus = t.title.startswith("LIBERO-Plus")
        head = ["Policy"] + [t.names.get(c, c) for c in t.columns] + ["Avg."] + (["Pooled"] if plus else [])
        out.append(f"### {t.title} success rate (%), mean over seeds")
        out += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for pol in t.policies():
            cells = [_pct(t.cell(pol, c), t.digits) for c in t.columns]
            avg = _pct(t.avg(pol), t.digits) + ("" if t.complete(pol) else "*")
            k, n = t.pooled(pol)
            pooled = [_pct(k / n if n else None, t.digits)] if plus else []
            out.append("| " + " | ".join([pol] + cells + [avg] + pooled) + " |")
            if t.substitutes[pol]:
                share = []
                for c in t.columns:
                    n = sum(x[1] for x in t.counts[pol].get(c, {}).values()) + t.errors[pol][c]
                    share.append(f"{100 * t.substitutes[pol][c] / n:.0f}%" if n else "-")
                out.append("| " + " | ".join([f"{pol}: substitute share"] + share + [""] +
                                             ([""] if plus else [])) + " |")
        if any(not t.complete(p) for p in t.policies()):
            out.append("\n\\* Avg. over the columns present only.")
        out.append("")
        if any(t.substitutes.values()):
            out.append("Substitute rows ran a native transform in place of an upstream scene that "
                       "needs LIBERO-Plus's assets.zip (fidelity=substitute).\n")
        if detail and t.title in ("LIBERO", "LIBERO-Plus") or detail and t.title.startswith("Pert"):
            out.append(detail_md(t))
    return "\n".join(out)


def detail_md(t: Table) -> str:
    lines = [f"#### {t.title}: detail", "| Policy | Column | per-seed (%) | std | successes / n "
             "| Wilson 95% | errors |", "|---|---|---|---|---|---|---|"]
    for pol in t.policies():
        for col in t.columns:
            seeds = t.counts[pol].get(col, {})
            if not seeds and not t.errors[pol][col]:
                continue
            per = ", ".join(f"s{s}: {100 * k / n:.{t.digits}f} ({k}/{n})" for s, (k, n)
                            in sorted(seeds.items()) if n)
            rates = [k / n for k, n in seeds.values() if n]
            k = sum(v[0] for v in seeds.values())
            n = sum(v[1] for v in seeds.values())
            lo, hi = stats.wilson(k, n)
            lines.append(f"| {pol} | {t.names.get(col, col)} | {per or '-'} | "
                         f"{100 * stats.std(rates):.2f} | {k} / {n} | "
                         f"{'-' if not n else f'{100 * lo:.1f}-{100 * hi:.1f}'} | "
                         f"{t.errors[pol][col]} |")
    return "\n".join(lines) + "\n"


def errors_md(rows: list[dict]) -> str:
    errs = collections.Counter((r["policy"], r["error"].split(":")[0]) for r in rows
                               if r["status"] != "ok")
    if not errs:
        return ""
    lines = ["### Errors (excluded from rates)", "| Policy | reason | episodes |", "|---|---|---|"]
    lines += [f"| {p} | {reason} | {n} |" for (p, reason), n in sorted(errs.items())]
    return "\n".join(lines) + "\n"


def as_records(tables: list[Table]) -> list[dict]:
    recs = []
    for t in tables:
        for pol in t.policies():
            for col in t.columns:
                for seed, (k, n) in sorted(t.counts[pol].get(col, {}).items()):
                    recs.append({"table": t.title, "policy": pol, "column": col, "seed": seed,
                                 "successes": k, "episodes": n,
                                 "rate": k / n if n else None})
                recs.append({"table": t.title, "policy": pol, "column": col, "seed": "mean",
                             "rate": t.cell(pol, col), "errors": t.errors[pol][col]})
            recs.append({"table": t.title, "policy": pol, "column": "Avg.", "seed": "mean",
                         "rate": t.avg(pol)})
            k, n = t.pooled(pol)
            recs.append({"table": t.title, "policy": pol, "column": "Pooled", "seed": "all",
                         "successes": k, "episodes": n, "rate": k / n if n else None})
    return recs


def render(paths, fmt: str = "md", detail: bool = False, compare=None, reference=None) -> str:
    rows = load(paths)
    tables = build_tables(rows, detail)
    if fmt == "json":
        return json.dumps(as_records(tables), indent=1)
    if fmt == "csv":
        recs = as_records(tables)
        buf = io.StringIO()
        w = csv.DictWriter(buf, ["table", "policy", "column", "seed", "successes", "episodes",
                                 "rate", "errors"], lineterminator="\n")
        w.writeheader()
        w.writerows(recs)
        return buf.getvalue()
    parts = [markdown(tables, detail), errors_md(rows)]
    if compare:
        from bench.compare import compare_md

        parts.append(compare_md(rows, *compare))
    if reference:
        from bench.reference import reference_md

        parts.append(reference_md(tables))
    return "\n".join(p for p in parts if p)
