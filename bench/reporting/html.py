"""``bench report --html FILE``: one self-contained page (no network: inline CSS, inline SVG
charts, a few lines of inline JavaScript).

- The tables are the markdown report's own text turned into HTML tables (``md_html``), so every
  cell, mark and note reads as in the markdown.
- Each chart (bench.reporting.plots) is drawn from the numbers of a table (aggregate.rate_of on
  the report's tables and on ``--by``'s groups, compare.comparison) and followed by those numbers,
  printed by the same functions as the markdown's cells.
- The episode gallery lists every row with links to its video, trace and recording, relative to
  the page's folder, for the files that exist; its filters are the inline script.
"""

from __future__ import annotations

import html
import os
import re
import urllib.parse
from pathlib import Path

from bench.core.errors import BenchError
from bench.core.vocab import DIMENSIONS, LIBERO_SUITES, SUITE_COLUMNS
from bench.reporting import plots
from bench.reporting.aggregate import (PLUS_NAMES, Table, benchmark_of, label_of, rate_of,
                                      reason_columns)
from bench.reporting.markdown import cell_md, group_cells, wilson_md

esc = html.escape


# --- the markdown's text as HTML ---------------------------------------------------------------
def _inline(text: str) -> str:
    """A markdown line's text as HTML: escaped, **bold**, `code`, \\* as *."""
    s = esc(text.replace("\\*", "\0"))
    s = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", s)
    s = re.sub(r"`(.+?)`", r"<code>\1</code>", s)
    return s.replace("\0", "*")


def _cell(text: str) -> str:
    text = text.strip().replace("\\|", "|")
    if len(text) > 2 and text.startswith("*") and text.endswith("*") and not \
            text.startswith("**"):
        return f"<em>{_inline(text[1:-1])}</em>"  # a reference row's cell
    return _inline(text)


def split_row(line: str) -> list[str]:
    """A markdown table line's cells (a "\\|" inside a cell is not a border)."""
    return re.split(r"(?<!\\)\|", line.strip()[1:-1])


def md_html(md: str) -> str:
    """The report's markdown (headings, tables, paragraphs; nothing else is written) as HTML."""
    out, para = [], []

    def flush():
        if para:
            out.append("<p>" + "<br>\n".join(_inline(x.rstrip()) for x in para) + "</p>")
            para.clear()

    lines = md.split("\n")
    i = 0
    while i < len(lines):
        ln = lines[i]
        if ln.startswith("#"):
            flush()
            n = min(6, len(ln) - len(ln.lstrip("#")))
            out.append(f"<h{n}>{_inline(ln.lstrip('#').strip())}</h{n}>")
        elif ln.startswith("|"):
            flush()
            block = []
            while i < len(lines) and lines[i].startswith("|"):
                block.append(lines[i])
                i += 1
            head, body = block[0], [b for b in block[1:] if not re.fullmatch(r"\|(-+\|)+", b)]
            out.append('<div class="scroll"><table class="md">\n<thead><tr>' + "".join(
                f"<th>{_cell(c)}</th>" for c in split_row(head)) + "</tr></thead>\n<tbody>\n"
                + "".join("<tr>" + "".join(f"<td>{_cell(c)}</td>" for c in split_row(b))
                          + "</tr>\n" for b in body) + "</tbody></table></div>")
            continue
        elif not ln.strip():
            flush()
        else:
            para.append(ln)
        i += 1
    flush()
    return "\n".join(out)


# --- charts, each followed by its numbers ------------------------------------------------------
def _numbers(kind: str, head: list[str], rows: list[list[str]]) -> str:
    """The numbers a chart draws, as a table (collapsed under the chart)."""
    return (f'<details><summary>The numbers in this chart</summary>\n<table class="numbers" '
            f'data-chart="{esc(kind)}">\n<thead><tr>'
            + "".join(f"<th>{esc(h)}</th>" for h in head) + "</tr></thead>\n<tbody>\n"
            + "".join("<tr>" + "".join(f"<td>{esc(c)}</td>" for c in r) + "</tr>\n"
                      for r in rows) + "</tbody></table></details>")


def _figure(svg: str, numbers: str, caption: str) -> str:
    return (f'<figure class="chart">{svg}<figcaption>{esc(caption)}</figcaption></figure>\n'
            + numbers)


def bar_charts(tables: list[Table]) -> list[str]:
    """Per LIBERO suite and per LIBERO-Plus dimension: each policy's cell with its Wilson 95%
    interval (aggregate.rate_of on the report's own tables)."""
    out = []
    for t in tables:
        if t.title not in ("LIBERO", "LIBERO-Plus"):
            continue
        cols = [c for c in t.shown() if any(t.counts[p].get(c) for p in t.policies())]
        if not cols:
            continue
        series = [(p, [rate_of(t, p, c) if t.counts[p].get(c) else None for c in cols])
                  for p in t.policies()]
        what = "dimension" if t.title == "LIBERO-Plus" else "suite"
        svg = plots.bars(f"{t.title}: success rate per {what}, Wilson 95% interval",
                         [t.names.get(c, c) for c in cols], series, f"bars{len(out)}")
        nums = [[p, t.names.get(c, c), cell_md(t, p, c), f"{r.successes} / {r.episodes}",
                 wilson_md(r)] for p, rs in series for c, r in zip(cols, rs) if r is not None]
        out.append(_figure(svg, _numbers(f"bars:{t.title}", [
            "Policy", "column", "rate (%)", "successes / n", "Wilson 95%"], nums),
            f"{t.title}: the bars are the table's cells (mean over seeds), the whiskers the "
            "Wilson 95% interval of the pooled successes / n."))
    return out


def dose_response_chart(variants: Table) -> str:
    """The sweep's rate against its level, per dimension and policy (``--by variant``'s
    sweep groups)."""
    keys = [k for k in variants.columns if k[0] == "LIBERO-Plus sweep" and k[5]]
    if not keys:
        return ""
    dims = sorted({k[4] for k in keys}, key=lambda d: (d not in DIMENSIONS, DIMENSIONS.index(d)
                                                       if d in DIMENSIONS else 0, d))
    panels, nums = [], []
    for dim in dims:
        curves = []
        for p in variants.policies():
            pts = [(float(k[5]), k) for k in keys if k[4] == dim and variants.counts[p].get(k)]
            pts.sort(key=lambda x: x[0])
            if pts:
                curves.append((p, [(x, rate_of(variants, p, k)) for x, k in pts]))
                for _, k in pts:
                    r = rate_of(variants, p, k)
                    nums.append([p, dim, k[5], cell_md(variants, p, k),
                                 f"{r.successes} / {r.episodes}", wilson_md(r)])
        panels.append((dim, curves))
    svg = plots.dose_response(panels, "dose")
    return _figure(svg, _numbers("dose", ["Policy", "dimension", "level", "rate (%)",
                                          "successes / n", "Wilson 95%"], nums),
                   "libero_plus_sweep: success rate against level, per dimension (the sweep's "
                   "groups of --by variant: all its tasks and suites at one level); the band is "
                   "the Wilson 95% interval.")


def _heat_column(key: tuple) -> tuple[tuple, str]:
    bench, _, _, _, dim, cond = key
    name = PLUS_NAMES.get(dim, dim) + (f" ({cond})" if cond else "")
    order = {"LIBERO": 0, "LIBERO-Plus": 1, "LIBERO-Plus sweep": 2}.get(bench, 3)
    dorder = (("clean",) + DIMENSIONS).index(dim) if dim in ("clean",) + DIMENSIONS else 99
    label = f"{name} (sweep)" if bench == "LIBERO-Plus sweep" else name
    return (order, dorder, cond, dim), label


def heatmaps(tasks: Table) -> list[str]:
    """Per policy: task x dimension (clean LIBERO beside), each cell its ``--by task`` group."""
    out = []
    for p in tasks.policies():
        keys = [k for k in tasks.columns if tasks.counts[p].get(k) or tasks.errors[p][k]]
        if not keys:
            continue
        cols = sorted({_heat_column(k) for k in keys})
        rows = sorted({(k[1], k[2]) for k in keys}, key=lambda r: (
            LIBERO_SUITES.index(r[0]) if r[0] in LIBERO_SUITES else 99, r[0],
            int(r[1]) if r[1].isdigit() else 0, r[1]))
        where = {((k[1], k[2]), _heat_column(k)): k for k in keys}
        values = [[None if (r, c) not in where else tasks.cell(p, where[(r, c)]) for c in cols]
                  for r in rows]
        svg = plots.heatmap(f"{p}: success rate per task and dimension",
                            [f"{SUITE_COLUMNS.get(s, s)} {tid}" for s, tid in rows],
                            [c[1] for c in cols], values, f"heat{len(out)}")
        nums = []
        for k in keys:
            r = rate_of(tasks, p, k)
            nums.append([p, *group_cells(k, "task"), cell_md(tasks, p, k),
                         f"{r.successes} / {r.episodes}", wilson_md(r)])
        out.append(_figure(svg, _numbers(f"heat:{p}", [
            "Policy", "benchmark", "suite", "task id", "task", "dimension", "rate (%)",
            "successes / n", "Wilson 95%"], nums),
            f"{p}: each cell is a task's rate in one dimension (--by task's groups; a sweep's "
            "levels pooled); grey: no ok episode."))
    return out


def compare_chart(c: dict) -> str:
    lines = c["lines"]
    svg = plots.differences(f"{c['a']} - {c['b']}: paired difference per group", lines,
                            "diff")
    nums = [[ln["group"] + ln["mark"], str(ln["pairs"]), f"{100 * ln['diff']:+.2f}",
             "- (one scene)" if ln["one_scene"] else
             f"[{100 * ln['low']:+.2f}, {100 * ln['high']:+.2f}]"] for ln in lines]
    return _figure(svg, _numbers("compare", ["group", "pairs", "diff (pp)", "95% CI"], nums),
                   "The paired comparison's differences with their 95% bootstrap intervals "
                   "(scenes resampled, a scene's seeds together).")


def failure_chart(fb: dict) -> str:
    """The failure breakdown's counts (aggregate.failure_breakdown), drawn above its table."""
    items = [(k, f) for k, f in fb.items() if f.failures]
    if not items:
        return ""
    labels = [f"{pol} / {col}" + ("" if bench == "LIBERO" else f" ({bench})")
              for (pol, bench, col), _ in items]
    reasons = [(r, [f.reasons[r] for _, f in items]) for r in reason_columns(fb.values())]
    progress = [("never started", [f.never_started for _, f in items]),
                ("partial", [f.partial for _, f in items]),
                ("near-miss", [f.near_misses for _, f in items]),
                ("not recorded", [f.failures - len(f.bests) for _, f in items])]
    return (f'<figure class="chart">{plots.failures(labels, reasons, progress, "fail")}'
            "<figcaption>The counts of the table below: per policy and suite or dimension, "
            "its failed episodes by end reason and by goal progress at best.</figcaption>"
            "</figure>\n")


# --- the episode gallery -----------------------------------------------------------------------
def _files(run_path: Path, sub: str) -> set[str]:
    try:
        return set(os.listdir(run_path / sub))
    except OSError:
        return set()


def video_name(row: dict) -> str:
    """The row's video file name, as bench.sim.video names it."""
    try:
        stem = (f"{row['task_suite']}_task{int(row['task_id']):02d}_{row['dimension']}"
                f"_init{int(row['init_state']):02d}_seed{row['seed']}_{row['episode_key'][:8]}")
    except (TypeError, ValueError):
        return ""
    return f"{stem}_{'success' if row.get('success') == '1' else 'failure'}.mp4"


def outcome(row: dict) -> str:
    if row["status"] != "ok":
        return "error"
    return "success" if int(row["success"]) else "failure"


def _links(row: dict, here: Path, listing: dict) -> str:
    run = row.get("_run")
    if run is None:
        return ""
    if run.path not in listing:  # each folder listed once, not once per row
        listing[run.path] = {s: _files(run.path, s) for s in ("videos", "traces", "recordings")}
    files = listing[run.path]
    out = []
    for what, sub, name in (("video", "videos", video_name(row)),
                            ("trace", "traces", f"{row['episode_key']}.npz"),
                            ("recording", "recordings", f"{row['episode_key']}.rrd")):
        if name and name in files[sub]:
            rel = os.path.relpath(run.path / sub / name, here)
            out.append(f'<a href="{esc(urllib.parse.quote(rel))}">{what}</a>')
    return " ".join(out)


GALLERY_FILTERS = (("outcome", "outcome"), ("policy", "policy"), ("suite", "suite"),
                   ("dimension", "dimension"), ("task", "task"))


def gallery(rows: list[dict], here: Path) -> str:
    """Every row, with links to its files, and filters by outcome, policy, suite, dimension and
    task."""
    listing: dict = {}
    order = sorted(rows, key=lambda r: (label_of(r), benchmark_of(r), r["task_suite"],
                                        str(r["task_id"]).zfill(4), r["dimension"],
                                        str(r.get("level") or ""), str(r.get("init_state")),
                                        int(r["seed"]), r["episode_key"]))
    values: dict[str, set] = {k: set() for k, _ in GALLERY_FILTERS}
    values["outcome"] = {"success", "failure", "error"}  # each may be chosen, even with none
    body = []
    for r in order:
        attrs = {"outcome": outcome(r), "policy": label_of(r), "suite": r["task_suite"],
                 "dimension": r["dimension"], "task": f"{r['task_suite']} {r['task_id']}"}
        for k, v in attrs.items():
            values[k].add(v)
        goal = r.get("goal_final") or ""
        cells = [label_of(r), benchmark_of(r), r["task_suite"], str(r["task_id"]),
                 r["dimension"], str(r.get("level") or ""), str(r.get("init_state") or ""),
                 str(r["seed"]), attrs["outcome"], r.get("end_reason") or "", goal,
                 r.get("steps") or ""]
        body.append("<tr " + " ".join(f'data-{k}="{esc(v)}"' for k, v in attrs.items()) + ">"
                    + "".join(f"<td>{esc(c)}</td>" for c in cells)
                    + f"<td>{_links(r, here, listing)}</td></tr>\n")
    selects = "".join(
        f'<label>{esc(name)} <select data-filter="{k}"><option value="">all</option>'
        + "".join(f'<option value="{esc(v)}">{esc(v)}</option>' for v in sorted(values[k]))
        + "</select></label> " for k, name in GALLERY_FILTERS)
    head = ["policy", "benchmark", "suite", "task", "dimension", "level", "init", "seed",
            "outcome", "end reason", "goal_final", "steps", "files"]
    return (f'<div class="filters">{selects}<span id="gallery-count">{len(body)} episodes'
            '</span></div>\n<table id="gallery">\n<thead><tr>'
            + "".join(f"<th>{h}</th>" for h in head) + "</tr></thead>\n<tbody>\n"
            + "".join(body) + "</tbody></table>")


SCRIPT = """
(function () {
  var rows = Array.prototype.slice.call(document.querySelectorAll("#gallery tbody tr"));
  var selects = Array.prototype.slice.call(document.querySelectorAll("select[data-filter]"));
  var count = document.getElementById("gallery-count");
  function apply() {
    var shown = 0;
    rows.forEach(function (tr) {
      var ok = selects.every(function (s) {
        return !s.value || tr.getAttribute("data-" + s.getAttribute("data-filter")) === s.value;
      });
      tr.hidden = !ok;
      if (ok) { shown += 1; }
    });
    count.textContent = shown + " of " + rows.length + " episodes shown";
  }
  // a link may choose the filters: report.html#outcome=failure&dimension=camera
  location.hash.replace(/^#/, "").split("&").forEach(function (kv) {
    var i = kv.indexOf("=");
    var want = decodeURIComponent(kv.slice(i + 1));
    selects.forEach(function (s) {
      if (i > 0 && s.getAttribute("data-filter") === decodeURIComponent(kv.slice(0, i)) &&
          Array.prototype.some.call(s.options, function (o) { return o.value === want; })) {
        s.value = want;
      }
    });
  });
  selects.forEach(function (s) { s.addEventListener("change", apply); });
  apply();
  document.documentElement.setAttribute("data-report-ready", String(rows.length));
})();
"""

STYLE = """
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1200px; color: #222;
       padding: 0 1em; }
h1 { font-size: 1.5em; } h2 { border-bottom: 1px solid #ccc; margin-top: 2em; }
h3 { font-size: 1.05em; margin-top: 1.4em; } h4 { font-size: 1em; }
.scroll { overflow-x: auto; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.85em; }
th, td { border: 1px solid #ddd; padding: 2px 6px; text-align: left; vertical-align: top; }
th { background: #f3f3f3; }
table.md td, table.numbers td { font-variant-numeric: tabular-nums; }
p { font-size: 0.85em; line-height: 1.4; }
nav a { margin-right: 1em; }
figure.chart { margin: 1em 0 0.2em 0; }
figure.chart svg { max-width: 100%; height: auto; }
svg * { stroke-linejoin: round; stroke-linecap: butt; }
figcaption { font-size: 0.8em; color: #555; }
details { margin-bottom: 1em; font-size: 0.9em; }
.filters { margin: 0.5em 0; font-size: 0.9em; }
.filters label { margin-right: 0.8em; }
#gallery-count { font-weight: bold; }
"""


def page(title: str, summary: str, sections: list[tuple[str, str, str]]) -> str:
    """The whole document: ``sections`` are (id, heading, HTML)."""
    nav = " ".join(f'<a href="#{sid}">{esc(h)}</a>' for sid, h, body in sections if body)
    body = "\n".join(f'<section id="{sid}">\n<h2>{esc(h)}</h2>\n{b}\n</section>'
                     for sid, h, b in sections if b)
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
            f"<title>{esc(title)}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n"
            f"<h1>{esc(title)}</h1>\n<p>{esc(summary)}</p>\n<nav>{nav}</nav>\n{body}\n"
            f"<script>{SCRIPT}</script>\n</body>\n</html>\n")


def write(path: Path, text: str) -> None:
    """Write the page whole: into a new file beside it, then renamed over it, so a report that
    fails leaves the old page (or none) and never half a page."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "x", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError as e:
        raise BenchError(f"--html {path} cannot be written ({e.strerror}); name a file in a "
                         "folder you can write") from None
    finally:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
