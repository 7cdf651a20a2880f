"""The report's arithmetic on hand-computed cases (pure functions over rows)."""

import json

import pytest

from bench import report, stats
from bench.results import COLUMNS, format_row


def row(policy, suite, seed, success, status="ok", dimension="clean", key=None, plus=False,
        error=""):
    r = {c: "" for c in COLUMNS}
    row.n += 1
    r.update(episode_key=key or f"k{row.n}", policy=policy, suite="libero_plus" if plus else suite,
             task_suite=suite, task_id=0, seed=seed, success=success if status == "ok" else "",
             status=status, dimension=dimension, error=error, level="")
    return r


row.n = 0


def write(tmp_path, rows, name="run"):
    d = tmp_path / name
    d.mkdir()
    with open(d / "episodes.csv", "w") as f:
        f.write(",".join(COLUMNS) + "\n")
        for r in rows:
            f.write(format_row(r))
    return d


def test_libero_table_mean_over_seeds_and_unweighted_avg(tmp_path):
    rows = []
    # seed 1: spatial 3/4, object 1/2; seed 2: spatial 1/4, object 2/2.
    for s, succ in ((1, [1, 1, 1, 0]), (2, [1, 0, 0, 0])):
        rows += [row("p", "libero_spatial", s, x) for x in succ]
    for s, succ in ((1, [1, 0]), (2, [1, 1])):
        rows += [row("p", "libero_object", s, x) for x in succ]
    rows.append(row("p", "libero_object", 1, "", status="error", error="step: boom"))
    d = write(tmp_path, rows)
    t = report.build_tables(report.load([d]))[0]
    assert t.cell("p", "libero_spatial") == pytest.approx((0.75 + 0.25) / 2)
    assert t.cell("p", "libero_object") == pytest.approx((0.5 + 1.0) / 2)
    assert t.avg("p") == pytest.approx((0.5 + 0.75) / 2)
    assert t.errors["p"]["libero_object"] == 1
    md = report.render([d])
    assert "| p | 50.0 | 75.0 | - | - | 62.5* |" in md
    assert "step" in md and "Errors" in md
    recs = json.loads(report.render([d], fmt="json"))
    sp = [r for r in recs if r["column"] == "libero_spatial" and r["seed"] == 1][0]
    assert (sp["successes"], sp["episodes"]) == (3, 4)


def test_plus_known_answer(tmp_path):
    """Rows built so that each dimension's rate is a chosen number reproduce it exactly."""
    chosen = {"camera": (1, 4), "robot": (2, 4), "language": (3, 4), "light": (4, 4),
              "background": (0, 4), "noise": (1, 2), "layout": (3, 6)}
    rows = []
    for seed in (42, 43):
        for dim, (k, n) in chosen.items():
            rows += [row("pol", "libero_goal", seed, int(i < k), dimension=dim, plus=True)
                     for i in range(n)]
    d = write(tmp_path, rows)
    t = [t for t in report.build_tables(report.load([d])) if t.title == "LIBERO-Plus"][0]
    for dim, (k, n) in chosen.items():
        assert t.cell("pol", dim) == k / n
    expected_avg = sum(k / n for k, n in chosen.values()) / 7
    assert t.avg("pol") == pytest.approx(expected_avg, abs=1e-12)
    ks = sum(k for k, _ in chosen.values())
    ns = sum(n for _, n in chosen.values())
    assert t.pooled("pol") == (2 * ks, 2 * ns)
    md = report.render([d])
    assert f"{100 * expected_avg:.2f}" in md and f"{100 * ks / ns:.2f}" in md


def test_latest_row_per_key_wins(tmp_path):
    rows = [row("p", "libero_goal", 1, "", status="error", key="same", error="policy: x"),
            row("p", "libero_goal", 1, 1, key="same")]
    d = write(tmp_path, rows)
    t = report.build_tables(report.load([d]))[0]
    assert t.cell("p", "libero_goal") == 1.0 and t.errors["p"]["libero_goal"] == 0


def test_wilson_known_values():
    lo, hi = stats.wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    assert stats.wilson(0, 4)[0] == 0.0
    assert stats.std([0.5, 0.7]) == pytest.approx(0.141421356, abs=1e-8)


def test_report_refuses_missing_path(tmp_path):
    from bench.errors import BenchError

    with pytest.raises(BenchError, match="does not exist"):
        report.render([tmp_path / "nope"])
    with pytest.raises(BenchError, match="no episodes.csv"):
        report.render([tmp_path])


def test_compare_known_answer(tmp_path):
    """A wins 3 pairs, B wins 1, 2 ties: diff = (4-2)/6 in A's favour, exact McNemar p."""
    a = [1, 1, 1, 0, 1, 0]
    b = [0, 0, 0, 1, 1, 0]
    rows = []
    for i, (x, y) in enumerate(zip(a, b)):
        for pol, s in (("A", x), ("B", y)):
            r = row(pol, "libero_goal", 42, s, dimension="camera", plus=True)
            r["scene_key"] = f"scene{i}"
            rows.append(r)
    d = write(tmp_path, rows)
    md = report.render([d], compare=("A", "B"))
    assert "| camera | 6 | 66.7 | 33.3 | +33.3 |" in md
    assert f"| {stats.mcnemar_p(1, 3):.3g} | 3 | 1 |" in md
    assert stats.mcnemar_p(1, 3) == pytest.approx(0.625)
    from bench.errors import BenchError

    with pytest.raises(BenchError, match="no ok rows for policy 'C'"):
        report.render([d], compare=("A", "C"))
