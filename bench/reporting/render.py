"""`bench report`: the run dirs' numbers as markdown (with a paired comparison, the paper's
reference rows, per-task or per-variant rates and the failure breakdown on request), csv or
json; and with ``html`` the same numbers as one self-contained page."""

from __future__ import annotations

from pathlib import Path

from bench.core.errors import BenchError
from bench.reporting.aggregate import build_groups, build_tables, failure_breakdown
from bench.reporting.compare import comparison, comparison_md
from bench.reporting.labels import pending
from bench.reporting.load import load_runs
from bench.reporting.markdown import (by_md, environment_md, errors_md, failures_md, markdown,
                                      runs_md)
from bench.reporting.records import failure_records, group_records, to_csv, to_json
from bench.reporting.reference import reference_md


def render(paths, fmt: str = "md", detail: bool = False, compare=None, reference=None,
           by: str | None = None, failures: bool = False, html: str | Path | None = None) -> str:
    """The report of the runs under ``paths``; ``compare`` is a pair of policies (or labels),
    ``reference`` prints the paper's rows beside the measured ones (markdown only); ``by``
    ("task" or "variant") adds each group's rate; ``failures`` the failure breakdown (json has
    it always). ``html`` (a file path) also writes the page (bench.reporting.html)."""
    if fmt != "md" and (compare or reference):
        raise BenchError("--compare and --reference print markdown tables only; drop --format "
                         f"{fmt}, or run the report twice")
    runs = load_runs(paths)
    rows = [r for run in runs for r in run.rows]
    waiting = pending(runs)
    tables = build_tables(rows, detail, waiting)
    groups = build_groups(rows, by, waiting) if by else None
    fb = failure_breakdown(rows)
    cmp = comparison(rows, *compare, waiting=waiting) if compare else None
    if fmt == "json":
        out = to_json(tables, (group_records(groups, by) if by else []) + failure_records(fb))
    elif fmt == "csv":
        out = to_csv(tables, (group_records(groups, by) if by else [])
                     + (failure_records(fb) if failures else []))
    else:
        parts = [runs_md(runs), environment_md(runs), markdown(tables, detail),
                 errors_md(rows, tables)]
        if by:
            parts.append(by_md(groups, by))
        if failures:
            parts.append(failures_md(fb))
        if compare:
            parts.append(comparison_md(cmp))
        if reference:
            parts.append(reference_md(tables, rows))
        out = "\n".join(p for p in parts if p)
    if html is not None:
        from bench.reporting.html import write

        write(Path(html), html_page(runs, rows, tables, Path(html), detail=detail,
                                    comparison=cmp, reference=reference, by=by,
                                    groups=groups, fb=fb, waiting=waiting))
    return out


def html_page(runs, rows, tables, path: Path, *, detail=False, comparison=None, reference=None,
              by=None, groups=None, fb=None, waiting=()) -> str:
    """The HTML report of the loaded runs (``render``'s numbers; ``comparison`` is
    compare.comparison's; ``path`` is where the page will lie: the gallery's links are relative
    to its folder)."""
    from bench.reporting import html

    tasks = groups if by == "task" else build_groups(rows, "task", waiting)
    variants = groups if by == "variant" else build_groups(rows, "variant", waiting)
    fb = failure_breakdown(rows) if fb is None else fb
    tables_md = "\n".join(p for p in (markdown(tables, detail), errors_md(rows, tables)) if p)
    about_md = "\n".join(p for p in (runs_md(runs), environment_md(runs)) if p)
    charts = html.bar_charts(tables) + [html.dose_response_chart(variants)] + html.heatmaps(tasks)
    sections = [("tables", "Success rates", html.md_html(tables_md)),
                ("charts", "Charts", "\n".join(c for c in charts if c))]
    if comparison:
        sections.append(("compare", "Paired comparison", html.compare_chart(comparison) + "\n"
                         + html.md_html(comparison_md(comparison))))
    if by:
        sections.append(("by", f"Per {by}", html.md_html(by_md(groups, by))))
    if reference:
        sections.append(("reference", "The paper's numbers", html.md_html(
            reference_md(tables, rows))))
    sections += [("failures", "Failure breakdown", html.failure_chart(fb)
                  + html.md_html(failures_md(fb))),
                 ("episodes", "Episodes", html.gallery(rows, path.resolve().parent)),
                 ("runs", "Runs and environment", html.md_html(about_md))]
    ok = sum(1 for r in rows if r["status"] == "ok")
    summary = (f"{len(rows)} episodes ({ok} ok, {len(rows) - ok} error rows) from {len(runs)} "
               f"run dir(s); policies: {', '.join(sorted({r['_label'] for r in rows}))}.")
    return html.page("libero-bench report", summary, sections)
