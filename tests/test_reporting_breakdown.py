"""`bench report --by task|variant` and `--failures` on hand-computed rows: each group's rate,
n and Wilson interval, how failures ended and how close they came, nothing dropped."""

import csv
import io
import json

import pytest

from bench.core.errors import BenchError
from bench.execution.rows import COLUMNS
from bench.reporting import stats
from bench.reporting.aggregate import build_groups, build_tables, failure_breakdown
from bench.reporting.load import load
from bench.reporting.render import render
from tests.helpers import run_bench

#: the columns the worker adds to a row (how the episode ended, the goal's progress)
GOAL = ["end_reason", "goal_final", "goal_best", "goal_held"]


def manifest(n, policy="p", suite="libero_plus", **config):
    return {"n_planned": n, "config": {"policy": policy, "policy_config": {}, "protocol": "openpi",
                                       "suite": suite, "seeds": [42], **config},
            "fingerprint": {"mujoco": "3.3.2"}}


def write_rows(d, rows, manifest=None, columns=None):
    """An episodes.csv written by hand, with the goal columns in its header (or ``columns``)."""
    d.mkdir(parents=True)
    if manifest is not None:
        (d / "manifest.json").write_text(json.dumps(manifest))
    cols = columns or COLUMNS + [c for c in GOAL if c not in COLUMNS]
    with open(d / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, cols, lineterminator="\n", extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, "") for c in cols})
    return d


_n = [0]


def ep(policy="p", suite="libero_plus", task_suite="libero_goal", task_id=0, dimension="camera",
       success=1, seed=42, level="", status="ok", task_name="", **kw):
    _n[0] += 1
    r = {"episode_key": f"k{_n[0]:05d}", "policy": policy, "suite": suite,
         "task_suite": task_suite, "task_id": task_id, "task_name": task_name,
         "dimension": dimension, "level": level, "fidelity": "exact", "init_state": 0,
         "seed": seed, "success": success if status == "ok" else "", "status": status,
         "error": "step: boom" if status == "error" else "", "steps": 10,
         "scene_key": f"s{_n[0]:05d}"}
    r.update(kw)
    return r


def plus_rows():
    """Two tasks of libero_goal under camera and light: task 0 camera 1/4 (seed 42) and 3/4
    (seed 43); task 1 camera 4/4 both seeds; light 2/4 both seeds for both tasks; one error row
    on task 1 light (seed 42)."""
    rows = []
    for seed, k0 in ((42, 1), (43, 3)):
        for i in range(4):
            rows.append(ep(task_id=0, dimension="camera", success=int(i < k0), seed=seed,
                           init_state=i, task_name=f"var_cam_{i}"))
            rows.append(ep(task_id=1, dimension="camera", success=1, seed=seed, init_state=i,
                           task_name=f"var_cam1_{i}"))
            for t in (0, 1):
                rows.append(ep(task_id=t, dimension="light", success=int(i < 2), seed=seed,
                               init_state=i, task_name=f"var_light{t}_{i}"))
    rows.append(ep(task_id=1, dimension="light", status="error", seed=42, init_state=9,
                   task_name="var_light1_9"))
    return rows


def test_by_task_rates_intervals_and_n_are_the_tables_own(tmp_path):
    rows = plus_rows()
    d = write_rows(tmp_path / "plus", rows, manifest(len(rows), seeds=[42, 43]))
    loaded = load([d])
    t = build_groups(loaded, "task")
    by = {(k[2], k[4]): k for k in t.columns}
    # task 0 camera: seed 42 1/4, seed 43 3/4: the cell is their mean, n pooled
    k = by[("0", "camera")]
    assert t.cell("p", k) == pytest.approx(0.5)
    assert k[3] == "open_the_middle_drawer_of_the_cabinet"  # the LIBERO task, not the variant
    md = render([d], by="task")
    lo, hi = stats.wilson(4, 8)
    assert (f"| p | LIBERO-Plus | libero_goal | 0 | open_the_middle_drawer_of_the_cabinet | "
            f"camera | 50.0 | 4 / 8 | {100 * lo:.1f}-{100 * hi:.1f} | 0 |") in md
    # the error row is counted beside the rate, which it leaves provisional
    line = next(ln for ln in md.splitlines() if "| put_the_bowl_on_the_stove | light |" in ln)
    assert line.startswith("| p | LIBERO-Plus | libero_goal | 1 | put_the_bowl_on_the_stove | ")
    assert line.endswith("| light | 50.0\u2020 | 4 / 8 | 21.5-78.5 | 1 |")
    # a group that is a whole column of the report reads as that column does
    task0 = [r for r in loaded if r["task_id"] == "0"]
    plus = next(t for t in build_tables(task0) if t.title == "LIBERO-Plus")
    one = build_groups(task0, "task")
    for dim in ("camera", "light"):
        col = next(c for c in one.columns if c[4] == dim)
        assert one.cell("p", col) == plus.cell("p", dim)
    assert sum(t.episodes("p", c) for c in t.columns) == len(rows)  # every row in a group
    recs = [r for r in json.loads(render([d], fmt="json", by="task"))
            if r["table"] == "LIBERO-Plus per task"]
    mean = [r for r in recs if r["seed"] == "mean" and r["task_id"] == "0"
            and r["dimension"] == "camera"][0]
    assert (mean["rate"], mean["successes"], mean["episodes"]) == (0.5, 4, 8)
    assert (mean["ci_low"], mean["ci_high"]) == pytest.approx((lo, hi))
    assert mean["interval"] == "wilson" and mean["final"] is True
    per_seed = sorted((r["seed"], r["successes"], r["episodes"]) for r in recs
                      if r["seed"] != "mean" and r["task_id"] == "0"
                      and r["dimension"] == "camera")
    assert per_seed == [(42, 1, 4), (43, 3, 4)]
    # csv: the report's records, then the groups' with their fields
    out = list(csv.DictReader(io.StringIO(render([d], fmt="csv", by="task"))))
    assert {r["table"] for r in out} >= {"LIBERO-Plus", "LIBERO-Plus per task"}
    assert [r["task_name"] for r in out if r["table"] == "LIBERO-Plus per task"][0]


def test_by_variant_official_ids_and_sweep_levels(tmp_path):
    from bench.suites.liberoplus import variants

    official = [v for v in variants() if v["task_suite"] == "libero_goal"][:3]
    rows = [ep(task_name=v["name"], dimension=v["dimension"], success=s, level="2")
            for v, s in zip(official, (1, 0, 1))]
    sweep = []
    for level, succ in ((1, [1, 1, 1, 0]), (3, [1, 0, 0, 0])):
        for ts, tid in (("libero_spatial", 0), ("libero_goal", 5)):
            for s in succ[:2] if ts == "libero_spatial" else succ[2:]:
                sweep.append(ep(suite="libero_plus_sweep", task_suite=ts, task_id=tid,
                                dimension="camera", level=str(level), success=s))
    write_rows(tmp_path / "off", rows, manifest(3))
    write_rows(tmp_path / "sw", sweep, manifest(len(sweep), suite="libero_plus_sweep"))
    md = render([tmp_path], by="variant")
    for v, s in zip(official, (1, 0, 1)):
        assert (f"| p | LIBERO-Plus | libero_goal | {v['id']} | {v['name']} | {v['dimension']} "
                f"| 2 | {100 * s:.1f} | {s} / 1 |") in md
    # the sweep's level: every task and suite at that level, one point of a dose-response curve
    assert "| p | LIBERO-Plus sweep | all | - | camera L1 | camera | 1 | 75.0 | 3 / 4 |" in md
    assert "| p | LIBERO-Plus sweep | all | - | camera L3 | camera | 3 | 25.0 | 1 / 4 |" in md
    # by task, the sweep's levels pool
    md = render([tmp_path / "sw"], by="task")
    assert "| p | LIBERO-Plus sweep | libero_spatial | 0 |" in md
    assert md.count("| p | LIBERO-Plus sweep |") == 2


def test_by_on_clean_and_perturbed_rows_keeps_every_row(tmp_path):
    rows = [ep(suite="libero_spatial", task_suite="libero_spatial", task_id=t, dimension="clean",
               success=int(t == 0), task_name=f"task{t}") for t in (0, 0, 1)]
    write_rows(tmp_path / "clean", rows, manifest(3, suite="libero_spatial"))
    pert = [ep(suite="libero_spatial", task_suite="libero_spatial", dimension="camera",
               success=1, task_name="task0")]
    write_rows(tmp_path / "pert", pert, manifest(1, suite="libero_spatial",
                                                 perturb=[["camera", {"azimuth": 5}]]))
    md = render([tmp_path], by="task")
    assert "| p | LIBERO | libero_spatial | 0 | task0 | clean | 100.0 | 2 / 2 |" in md
    assert "| p | LIBERO | libero_spatial | 1 | task1 | clean | 0.0 | 0 / 1 |" in md
    assert ("| p | Perturbed | libero_spatial | 0 | task0 | camera (camera:azimuth=5) | "
            "100.0 |") in md
    md = render([tmp_path], by="variant")
    assert "| p | LIBERO | libero_spatial | - | clean | clean | - | 66.7 | 2 / 3 |" in md
    assert "| p | Perturbed | libero_spatial | - | camera:azimuth=5 | camera | - | 100.0 |" in md


def test_failures_end_reasons_goal_progress_and_unknown(tmp_path):
    rows = [
        ep(success=1, end_reason="success", goal_final="1.0", goal_best="1.0"),
        ep(success=0, end_reason="max_steps", goal_final="0.0", goal_best="0.0"),
        ep(success=0, end_reason="max_steps", goal_final="0.25", goal_best="0.75"),
        ep(success=0, end_reason="invalid_action", goal_final="0.25", goal_best="0.25"),
        ep(success=0, end_reason="sim_unstable", goal_final="0.5", goal_best="0.5"),
        ep(success=0),  # a row of an older run: no end reason, no goal
        ep(status="error"),
        ep(dimension="light", success=0, end_reason="timeout", goal_final="x", goal_best=""),
    ]
    d = write_rows(tmp_path / "run", rows, manifest(len(rows)))
    fb = failure_breakdown(load([d]))
    cam = fb[("p", "LIBERO-Plus", "camera")]
    assert (cam.episodes, cam.failures, cam.error_rows) == (6, 5, 1)
    assert dict(cam.reasons) == {"max_steps": 2, "invalid_action": 1, "sim_unstable": 1,
                                 "unknown": 1}
    assert cam.mean_final == pytest.approx(0.25) and cam.mean_best == pytest.approx(0.375)
    assert (cam.never_started, cam.partial, cam.near_misses) == (1, 1, 2)
    md = render([d], failures=True)
    assert ("| p | LIBERO-Plus | camera | 6 | 5 | 2 | 1 | 1 | 0 | 0 | 1 | 4 | 0.25 | 0.38 | "
            "1 | 1 | 2 | 1 |") in md
    # an end reason outside the list gets a column of its own; an unreadable goal is unknown
    assert "| error | timeout | unknown | goal recorded |" in md
    assert "| p | LIBERO-Plus | light | 1 | 1 | 0 | 0 | 0 | 0 | 1 | 0 | 0 | - | - |" in md
    assert "unknown: 1 failure(s) whose rows do not record how they ended" in md
    assert "Failure breakdown" not in render([d])  # markdown: only with --failures
    recs = [r for r in json.loads(render([d], fmt="json")) if r["table"] == "Failure breakdown"]
    assert [(r["column"], r["failures"], r["end_reason.unknown"], r["near_miss"]) for r in recs] \
        == [("camera", 5, 1, 2), ("light", 1, 0, 0)]
    assert "Failure breakdown" not in render([d], fmt="csv")
    assert "end_reason.max_steps" in render([d], fmt="csv", failures=True).splitlines()[0]


def test_rows_without_the_goal_columns_count_as_unknown(tmp_path):
    """A run dir written before end_reason and the goal columns existed."""
    rows = [ep(success=0), ep(success=1), ep(success=0, dimension="noise")]
    d = write_rows(tmp_path / "old", rows, manifest(3),
                   columns=[c for c in COLUMNS if c not in GOAL])
    md = render([d], failures=True)
    assert ("| p | LIBERO-Plus | camera | 2 | 1 | 0 | 0 | 0 | 0 | 1 | 0 | - | - | 0 | 0 | 0 | "
            "0 |") in md
    assert "| p | LIBERO-Plus | noise | 1 | 1 | 0 | 0 | 0 | 0 | 1 | 0 |" in md


def test_bad_by_and_html_targets_are_one_line_errors_and_overwrite_nothing(tmp_path):
    d = write_rows(tmp_path / "run", [ep(success=1)], manifest(1))
    p = run_bench("report", str(d), "--by", "nonsense")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "invalid choice: 'nonsense'" in p.stderr and p.stdout == ""
    with pytest.raises(BenchError, match="--by must be one of task, variant"):
        from bench import api

        api.report([str(d)], by="nonsense")
    existing = tmp_path / "keep.csv"
    existing.write_text("precious")
    for target, match in ((tmp_path / "missing" / "r.html", "does not exist"),
                          (tmp_path / "run", "is a folder"),
                          (existing, "does not end in .html")):
        p = run_bench("report", str(d), "--html", str(target))
        assert p.returncode == 2 and p.stdout == "", target
        assert len(p.stderr.strip().splitlines()) == 1 and match in p.stderr, p.stderr
    assert existing.read_text() == "precious" and (tmp_path / "run" / "episodes.csv").is_file()
    assert not (tmp_path / "missing").exists()
    # a page already there is replaced only by a whole new one: a report that fails leaves it
    page = tmp_path / "r.html"
    page.write_text("old page")
    p = run_bench("report", str(tmp_path / "nope"), "--html", str(page))
    assert p.returncode == 2 and page.read_text() == "old page"
    p = run_bench("report", str(d), "--html", str(page))
    assert p.returncode == 0 and page.read_text().startswith("<!DOCTYPE html>")
    assert p.stderr.strip() == f"html report: {page}"
    assert [f.name for f in tmp_path.iterdir() if f.name.startswith(".")] == []
