"""The HTML report's charts, drawn by matplotlib (its SVG backend, text as paths: no font to
fetch) and returned as inline ``<svg>`` text. Each takes numbers the tables are made of
(aggregate.Rate, compare.comparison's lines) and draws them as given: nothing is computed here.
"""

from __future__ import annotations

import io
import re

#: matplotlib's default cycle (tab10): one colour per policy label, the same in every chart
COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf")


def colour(i: int) -> str:
    return COLOURS[i % len(COLOURS)]


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=72, layout="constrained")


def to_svg(fig, prefix: str) -> str:
    """The figure as an ``<svg>`` element for an HTML page: no XML prologue, no metadata, its
    ids prefixed (several charts share one page), the same bytes for the same figure."""
    import matplotlib

    buf = io.StringIO()
    with matplotlib.rc_context({"svg.fonttype": "path", "svg.hashsalt": prefix,
                                "svg.id": None}):
        fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None,
                                                 "Format": None, "Type": None})
    text = buf.getvalue()
    text = text[text.index("<svg"):]
    text = re.sub(r"<metadata>.*?</metadata>\s*", "", text, flags=re.S)
    text = re.sub(r'<style type="text/css">.*?</style>', "", text, flags=re.S)
    text = re.sub(r'\bid="([^"]+)"', lambda m: f'id="{prefix}-{m.group(1)}"', text)
    text = re.sub(r'href="#([^"]+)"', lambda m: f'href="#{prefix}-{m.group(1)}"', text)
    return re.sub(r"url\(#([^)]+)\)", lambda m: f"url(#{prefix}-{m.group(1)})", text)


def _legend(fig, ax, n: int) -> None:
    if n > 1:
        fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center",
                   ncols=min(n, 3), fontsize=9, frameon=False)


def bars(title: str, columns: list[str], series: list[tuple[str, list]], prefix: str) -> str:
    """Grouped bars: per policy (``series``: label, one Rate or None per column) its rate in %,
    with the Wilson 95% interval as an error bar."""
    fig = _figure(max(6.0, 0.35 * len(columns) * max(1, len(series)) + 2), 3.6)
    ax = fig.add_subplot()
    width = 0.8 / max(1, len(series))
    for i, (label, rs) in enumerate(series):
        xs = [j + (i - (len(series) - 1) / 2) * width for j in range(len(columns))]
        pts = [(x, r) for x, r in zip(xs, rs) if r is not None and r.rate is not None]
        if not pts:
            continue
        ys = [100 * r.rate for _, r in pts]
        err = [[max(0.0, y - 100 * r.low) for y, (_, r) in zip(ys, pts)],
               [max(0.0, 100 * r.high - y) for y, (_, r) in zip(ys, pts)]]
        ax.bar([x for x, _ in pts], ys, width, yerr=err, capsize=3, label=label,
               color=colour(i), error_kw={"elinewidth": 1})
    ax.set_xticks(range(len(columns)), columns)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success rate (%)")
    ax.set_title(title, fontsize=11)
    ax.grid(axis="y", alpha=0.3)
    _legend(fig, ax, len(series))
    return to_svg(fig, prefix)


def dose_response(panels: list[tuple[str, list[tuple[str, list[tuple[float, object]]]]]],
                  prefix: str) -> str:
    """One panel per dimension: per policy its rate (%) against the level, the Wilson 95%
    interval as a band (``panels``: dimension, [(label, [(level, Rate)])])."""
    cols = min(4, len(panels))
    rows = -(-len(panels) // cols)
    fig = _figure(3.2 * cols + 0.5, 2.6 * rows + 0.8)
    axes = fig.subplots(rows, cols, squeeze=False, sharey=True)
    labels: dict[str, int] = {}
    for k, (dim, curves) in enumerate(panels):
        ax = axes[k // cols][k % cols]
        for label, pts in curves:
            i = labels.setdefault(label, len(labels))
            pts = [(x, r) for x, r in pts if r.rate is not None]
            if not pts:
                continue
            xs = [x for x, _ in pts]
            ax.fill_between(xs, [100 * r.low for _, r in pts], [100 * r.high for _, r in pts],
                            color=colour(i), alpha=0.15, linewidth=0)
            ax.plot(xs, [100 * r.rate for _, r in pts], marker="o", color=colour(i),
                    label=label)
        ax.set_title(dim, fontsize=10)
        ax.set_ylim(-3, 103)
        ax.set_xlabel("level")
        ax.grid(alpha=0.3)
        if k % cols == 0:
            ax.set_ylabel("success rate (%)")
        levels = sorted({x for _, pts in curves for x, _ in pts})
        ax.set_xticks(levels, [f"{x:g}" for x in levels])
    for k in range(len(panels), rows * cols):
        axes[k // cols][k % cols].set_visible(False)
    _legend(fig, axes[0][0], len(labels))
    return to_svg(fig, prefix)


def heatmap(title: str, rows: list[str], columns: list[str], values: list[list], prefix: str
            ) -> str:
    """Rates (fractions, None where a cell has no ok episode) of tasks (rows) by dimension
    (columns), each cell written in %."""
    import numpy as np

    grid = np.array([[np.nan if v is None else 100 * v for v in row] for row in values],
                    dtype=float)
    fig = _figure(max(4.5, 0.75 * len(columns) + 2.5), max(2.4, 0.28 * len(rows) + 1.4))
    ax = fig.add_subplot()
    img = ax.imshow(np.ma.masked_invalid(grid), cmap="RdYlGn", vmin=0, vmax=100,
                    aspect="auto")
    ax.set_xticks(range(len(columns)), columns, rotation=30, ha="right")
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    ax.set_facecolor("#dddddd")  # no episode: grey
    if grid.size <= 600:
        for i, row in enumerate(values):
            for j, v in enumerate(row):
                if v is not None:  # white on the colour map's dark ends
                    ax.text(j, i, f"{100 * v:.0f}", ha="center", va="center", fontsize=7,
                            color="white" if v < 0.2 or v > 0.85 else "black")
    ax.set_title(title, fontsize=11)
    fig.colorbar(img, ax=ax, label="success rate (%)", shrink=0.8)
    return to_svg(fig, prefix)


def differences(title: str, lines: list[dict], prefix: str) -> str:
    """A paired comparison's differences (pp) with their 95% bootstrap intervals, one line per
    group (compare.comparison's lines; one with a single scene has no interval to draw)."""
    fig = _figure(9.0, 0.3 * len(lines) + 1.4)
    ax = fig.add_subplot()
    ys = list(range(len(lines)))[::-1]
    for y, ln in zip(ys, lines):
        d = 100 * ln["diff"]
        err = None if ln["one_scene"] else [[d - 100 * ln["low"]], [100 * ln["high"] - d]]
        ax.errorbar([d], [y], xerr=err, fmt="o", capsize=3,
                    color=colour(0) if ln["kind"] == "group" else "#333333")
    ax.axvline(0, color="#888888", lw=1)
    ax.set_yticks(ys, [ln["group"] for ln in lines], fontsize=8)
    ax.set_xlabel("difference (pp), 95% paired bootstrap interval")
    ax.set_title(title, fontsize=11)
    ax.grid(axis="x", alpha=0.3)
    return to_svg(fig, prefix)


def failures(rows: list[str], reasons: list[tuple[str, list[int]]],
             progress: list[tuple[str, list[int]]], prefix: str) -> str:
    """Two panels of stacked horizontal bars, one bar per row of the failure breakdown: its
    failures by end reason, and by how much of the goal held at best (``reasons`` and
    ``progress``: segment name, one count per row)."""
    fig = _figure(10.0, 0.32 * len(rows) + 1.8)
    axes = fig.subplots(1, 2, sharey=True)
    ys = list(range(len(rows)))[::-1]
    for ax, (title, segs) in zip(axes, (("how the failures ended", reasons),
                                        ("goal progress at best", progress))):
        left = [0] * len(rows)
        for i, (name, counts) in enumerate(segs):
            if any(counts):
                ax.barh(ys, counts, left=left, label=name, color=colour(i), height=0.7)
            left = [a + b for a, b in zip(left, counts)]
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("failed episodes")
        ax.grid(axis="x", alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    axes[0].set_yticks(ys, rows, fontsize=8)
    return to_svg(fig, prefix)
