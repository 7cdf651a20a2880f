"""`bench report --html`: the page as a person sees it. Headless Chromium opens it from disk
(nothing else can load: no network, no external file), screenshots it, and dumps the DOM after
its script ran; its table cells are the markdown report's, its charts' numbers those of the same
functions, its gallery's links open the run dir's files.

Chromium is Debian's package, which scripts/install.sh installs: where it is missing these tests
fail under CI (CI=true) and are skipped only on a developer machine without it.
"""

import json
import os
import re
import shutil
import subprocess
import urllib.parse
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from bench.reporting import plots
from bench.reporting.render import render
from tests.helpers import FAST, run_bench
from tests.test_reporting_breakdown import ep, manifest, write_rows

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture
def chromium():
    if CHROMIUM is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed: scripts/install.sh installs it "
                        "(apt-get install chromium)", pytrace=False)
        pytest.skip("chromium is not installed (apt-get install chromium); CI fails here")
    return CHROMIUM


def browse(exe: str, page: Path, tmp: Path, *args: str, fragment: str = ""):
    profile = tmp / f"profile{len(list(tmp.glob('profile*')))}"
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0",
           *args, page.resolve().as_uri() + fragment]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-2000:]
    # the page writes nothing to the console: any message there (an uncaught error too) is wrong
    console = [ln for ln in p.stderr.splitlines() if "CONSOLE" in ln or "Uncaught" in ln]
    assert not console, console
    return p


def look(exe: str, page: Path, tmp: Path, fragment: str = "") -> str:
    """The DOM once the page's script ran; and a screenshot that is not blank."""
    dom = browse(exe, page, tmp, "--dump-dom", fragment=fragment).stdout
    shot = tmp / f"{page.stem}.png"
    browse(exe, page, tmp, f"--screenshot={shot}", "--window-size=1280,2000")
    from PIL import Image

    px = np.asarray(Image.open(shot).convert("L"), dtype=float)
    assert px.shape == (2000, 1280)
    assert px.std() > 20 and (px < 128).mean() > 0.01, "the screenshot is blank"
    return dom


class Tables(HTMLParser):
    """Every table of a page: its class, data-chart, id, and rows of cell texts; and every link."""

    def __init__(self):
        super().__init__()
        self.tables, self.links, self._cell, self._row = [], [], None, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self.tables.append({"class": a.get("class"), "chart": a.get("data-chart"),
                                "id": a.get("id"), "rows": []})
        elif tag == "tr":
            self._row = []
            self.tables[-1]["rows"].append(self._row)
        elif tag in ("td", "th"):
            self._cell = []
        elif tag == "a":
            self.links.append(a.get("href"))

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self._row.append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


def parse(text: str) -> Tables:
    t = Tables()
    t.feed(text)
    return t


def md_tables(md: str) -> list[list[list[str]]]:
    """The markdown's tables, each its rows of cells, the markup a browser does not show
    (bold, code, a reference row's italics, an escaped pipe) taken off."""
    out, cur = [], None
    for ln in md.split("\n"):
        if ln.startswith("|"):
            if cur is None:
                cur = []
                out.append(cur)
            if re.fullmatch(r"\|(-+\|)+", ln):
                continue
            cells = []
            for c in re.split(r"(?<!\\)\|", ln.strip()[1:-1]):
                c = c.strip().replace("\\|", "|").replace("**", "").replace("`", "")
                if len(c) > 2 and c[0] == "*" and c[-1] == "*":
                    c = c[1:-1]
                cells.append(c.replace("\\*", "*"))
            cur.append(cells)
        else:
            cur = None
    return out


def assert_same_tables(page: str, md: str) -> Tables:
    """The page's report tables are the markdown's, cell for cell."""
    t = parse(page)
    html_tabs = sorted(x["rows"] for x in t.tables if x["class"] == "md")
    assert html_tabs == sorted(md_tables(md))
    return t


def chart_numbers(t: Tables, kind: str) -> list[list[str]]:
    return [row for x in t.tables if x["chart"] == kind for row in x["rows"][1:]]


def self_contained(page: str) -> None:
    """Nothing to fetch: no script or style file, no image source, no font, every link a file
    beside the page or a place in it."""
    assert not re.search(r"<link\b|\bsrc=|@import|@font-face|url\((?!#)", page)
    hrefs = re.findall(r'\bhref="([^"]*)"', page)
    assert all(h.startswith("#") or "://" not in h and not h.startswith("/") for h in hrefs)


# --- a real run dir: the simulator's rows and videos --------------------------------------------
@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("real") / "runs" / "spatial"
    run_bench("run", "--policy", "random", "--suite", "libero_spatial", "--tasks", "0",
              "--episodes-per-task", "2", *FAST, "--video", "--no-traces", "--out", str(d),
              timeout=600, check=True)
    return d


@pytest.mark.sim
def test_a_real_run_dir_as_a_page(real_run, chromium, tmp_path):
    import csv

    with open(real_run / "episodes.csv", newline="") as f:
        keys = [r["episode_key"] for r in csv.DictReader(f)]
    assert len(keys) == 2
    # a trace for the first episode, a recording for the second: each linked only where it is
    (real_run / "traces").mkdir(exist_ok=True)
    (real_run / "traces" / f"{keys[0]}.npz").write_bytes(b"trace")
    (real_run / "recordings").mkdir(exist_ok=True)
    (real_run / "recordings" / f"{keys[1]}.rrd").write_bytes(b"rrd")
    out = tmp_path / "site"
    out.mkdir()
    page = out / "report.html"
    p = run_bench("report", str(real_run), "--html", str(page), check=True)
    md = run_bench("report", str(real_run), "--failures", check=True).stdout
    assert p.stdout == run_bench("report", str(real_run), check=True).stdout  # stdout as before
    text = page.read_text(encoding="utf-8")
    self_contained(text)
    dom = look(chromium, page, tmp_path)
    assert 'data-report-ready="2"' in dom and "2 of 2 episodes shown" in dom
    t = assert_same_tables(dom, md)
    assert "| random | 0.00\u00a7 | - | - | - | 0.00*\u00a7 |" in md
    # the bars' numbers are the LIBERO table's cells
    assert chart_numbers(t, "bars:LIBERO")[0][:3] == ["random", "Spatial", "0.00\u00a7"]
    # the gallery: each episode's video, its trace or recording, relative to the page
    links = [h for h in t.links if not h.startswith("#")]
    files = sorted(Path(os.path.normpath(out / urllib.parse.unquote(h))) for h in links)
    assert all(f.is_file() for f in files) and len(files) == 4
    assert all(not h.startswith("/") and h.startswith("../") for h in links)
    assert sorted(f.parent.name for f in files) == ["recordings", "traces", "videos", "videos"]
    assert len(list((real_run / "videos").glob("*.mp4"))) == 2
    # a link may choose the gallery's filters: the random policy succeeded nowhere
    dom = browse(chromium, page, tmp_path, "--dump-dom", fragment="#outcome=success").stdout
    assert "0 of 2 episodes shown" in dom
    dom = browse(chromium, page, tmp_path, "--dump-dom", fragment="#outcome=failure").stdout
    assert "2 of 2 episodes shown" in dom


# --- LIBERO-Plus, a sweep, two policies, the failure columns ------------------------------------
def plus_and_sweep(root: Path) -> list[Path]:
    """Two policies on the same official variants and sweep levels, with end reasons and goal
    progress; one older run of B without them."""
    from bench.suites.liberoplus import variants

    official = [v for dim in ("camera", "light") for v in [
        v for v in variants() if v["task_suite"] == "libero_goal" and v["dimension"] == dim][:6]]
    dirs = []
    for pol, shift in (("A", 0), ("B", 1)):
        rows = []
        for i, v in enumerate(official):
            s = int((i + shift) % 3 != 0)
            rows.append(ep(policy=pol, task_id=i % 2, task_name=v["name"],
                           dimension=v["dimension"], success=s, level="1",
                           scene_key=f"off{i}", end_reason="success" if s else "max_steps",
                           goal_final="1.0" if s else "0.5", goal_best="1.0" if s else "0.5"))
        dirs.append(write_rows(root / f"{pol}_plus", rows, manifest(len(rows), policy=pol)))
        rows = []
        for level in (1, 2, 3):
            for tid in (0, 1, 2):
                s = int(tid + shift >= level)
                rows.append(ep(policy=pol, suite="libero_plus_sweep", task_suite="libero_spatial",
                               task_id=tid, dimension="camera", level=str(level), success=s,
                               scene_key=f"sw{level}{tid}", task_name=f"t{tid}",
                               end_reason="success" if s else "invalid_action",
                               goal_final="1.0" if s else "0.0", goal_best="1.0" if s else "0.0"))
        dirs.append(write_rows(root / f"{pol}_sweep", rows, manifest(
            len(rows), policy=pol, suite="libero_plus_sweep")))
    return dirs


def test_libero_plus_sweep_and_compare_as_a_page(chromium, tmp_path):
    plus_and_sweep(tmp_path / "runs")
    page = tmp_path / "report.html"
    md = render([tmp_path / "runs"], compare=("A", "B"), failures=True, html=page)
    text = page.read_text(encoding="utf-8")
    self_contained(text)
    assert len(re.findall(r"<svg\b", text)) == 6  # bars, dose-response, 2 heat-maps, diff, fails
    dom = look(chromium, page, tmp_path)
    assert 'data-report-ready="42"' in dom  # every row in the gallery
    t = assert_same_tables(dom, md)
    # the charts' numbers are the tables': bars = the LIBERO-Plus cells, heat-map = --by task,
    # dose-response = --by variant, differences = the paired comparison
    plus = next(tab for tab in md_tables(md) if tab[0][:3] == ["Policy", "Cam.", "Robot"])
    head = plus[0]
    cells = {(row[0], head[j]): row[j] for row in plus[1:] for j in range(1, len(head))}
    bars = chart_numbers(t, "bars:LIBERO-Plus")
    assert len(bars) == 4 and all(cells[(r[0], r[1])] == r[2] for r in bars)
    by_task = [r[:9] for r in md_tables(render([tmp_path / "runs"], by="task"))[-1][1:]]
    heat = chart_numbers(t, "heat:A") + chart_numbers(t, "heat:B")
    assert sorted(heat) == sorted(by_task)
    by_variant = md_tables(render([tmp_path / "runs"], by="variant"))[-1][1:]
    sweep = [[r[0], r[5], r[6], *r[7:10]] for r in by_variant if r[1] == "LIBERO-Plus sweep"]
    assert sorted(chart_numbers(t, "dose")) == sorted(sweep) and len(sweep) == 6
    cmp_rows = next(tab for tab in md_tables(md) if tab[0][0] == "group")[1:]
    diffs = chart_numbers(t, "compare")
    assert [[r[0], r[1], r[5], r[6].replace(" (resampled within groups)", "")]
            for r in cmp_rows] == diffs
    # the gallery's filters, chosen by a link
    dom = browse(chromium, page, tmp_path, "--dump-dom",
                 fragment="#policy=B&dimension=camera&outcome=failure").stdout
    want = sum(int(row[4]) for row in failure_rows(md) if row[0] == "B" and row[2] == "camera")
    assert want > 0 and f"{want} of 42 episodes shown" in dom


def failure_rows(md: str) -> list[list[str]]:
    return next(tab for tab in md_tables(md) if tab[0][:3] == ["Policy", "benchmark", "column"]
                and "failures" in tab[0])[1:]


def test_every_plotted_number_is_the_tables(tmp_path, monkeypatch):
    """What matplotlib is handed is what the markdown prints (capture the plotting calls)."""
    plus_and_sweep(tmp_path / "runs")
    seen: dict[str, list] = {}
    for name in ("bars", "dose_response", "heatmap", "differences", "failures"):
        real = getattr(plots, name)
        monkeypatch.setattr(plots, name, lambda *a, _real=real, _n=name, **k: (
            seen.setdefault(_n, []).append(a), _real(*a, **k))[1])
    md = render([tmp_path / "runs"], compare=("A", "B"), failures=True,
                html=tmp_path / "r.html")
    plus = next(tab for tab in md_tables(md) if tab[0][:3] == ["Policy", "Cam.", "Robot"])
    cells = {(row[0], plus[0][j]): row[j] for row in plus[1:] for j in range(1, len(plus[0]))}
    (_, columns, series, _), = [a for a in seen["bars"] if a[0].startswith("LIBERO-Plus")]
    for label, rates in series:
        for col, r in zip(columns, rates):
            assert cells[(label, col)].startswith(f"{100 * r.rate:.2f}")
    by_variant = md_tables(render([tmp_path / "runs"], by="variant"))[-1][1:]
    (panels, _), = seen["dose_response"]
    drawn = sorted((label, dim, f"{x:g}", f"{100 * r.rate:.1f}", f"{r.successes} / {r.episodes}")
                   for dim, curves in panels for label, pts in curves for x, r in pts)
    assert drawn == sorted((r[0], r[5], r[6], r[7], r[8]) for r in by_variant
                           if r[1] == "LIBERO-Plus sweep")
    by_task = md_tables(render([tmp_path / "runs"], by="task"))[-1][1:]
    for title, rows, cols, values, _ in seen["heatmap"]:
        label = title.split(":")[0]
        drawn = sorted(f"{100 * v:.1f}" for row in values for v in row if v is not None)
        assert drawn == sorted(r[6].rstrip("*\u2020\u2021\u00a7") for r in by_task
                               if r[0] == label)
    cmp_rows = next(tab for tab in md_tables(md) if tab[0][0] == "group")[1:]
    (_, lines, _), = seen["differences"]
    assert [f"{100 * ln['diff']:+.2f}" for ln in lines] == [r[5] for r in cmp_rows]
    fails = failure_rows(md)
    (labels, reasons, progress, _), = seen["failures"]
    drawn = {name: counts for name, counts in reasons + progress}
    with_failures = [r for r in fails if r[4] != "0"]
    head = next(tab for tab in md_tables(md) if tab[0][:3] == ["Policy", "benchmark", "column"]
                and "failures" in tab[0])[0]
    for name in ("max_steps", "invalid_action", "unknown", "never started", "near-miss"):
        assert drawn[name] == [int(r[head.index(name)]) for r in with_failures]


def test_json_of_the_same_runs_carries_the_failures(tmp_path):
    plus_and_sweep(tmp_path / "runs")
    recs = json.loads(render([tmp_path / "runs"], fmt="json"))
    fails = [r for r in recs if r["table"] == "Failure breakdown"]
    assert sum(r["episodes"] for r in fails) == 42
    assert {(r["policy"], r["benchmark"], r["column"]) for r in fails} == {
        (p, b, c) for p in "AB" for b, c in (("LIBERO-Plus", "camera"), ("LIBERO-Plus", "light"),
                                             ("LIBERO-Plus sweep", "camera"))}
