"""The report's arithmetic on hand-computed cases (pure functions over rows)."""

import json

import pytest

from bench.core.errors import BenchError
from bench.execution.rundir import COLUMNS, format_row
from bench.reporting import stats
from bench.reporting.aggregate import LIBERO_COLS, LIBERO_FULL, PLUS_COLS, PLUS_FULL, build_tables
from bench.reporting.load import load
from bench.reporting.render import render


def row(policy, suite, seed, success, status="ok", dimension="clean", key=None, plus=False,
        error=""):
    r = {c: "" for c in COLUMNS}
    row.n += 1
    r.update(episode_key=key or f"k{row.n}", policy=policy, suite="libero_plus" if plus else suite,
             task_suite=suite, task_id=0, seed=seed, success=success if status == "ok" else "",
             status=status, dimension=dimension, error=error, level="")
    return r


row.n = 0


def write(tmp_path, rows, name="run", manifest=None):
    d = tmp_path / name
    d.mkdir(parents=True)
    if manifest is not None:
        (d / "manifest.json").write_text(json.dumps(manifest))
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
    d = write(tmp_path, rows, manifest=manifest(len(rows), seeds=[1, 2]))
    t = build_tables(load([d]))[0]
    assert t.cell("p", "libero_spatial") == pytest.approx((0.75 + 0.25) / 2)
    assert t.cell("p", "libero_object") == pytest.approx((0.5 + 1.0) / 2)
    assert t.avg("p") == pytest.approx((0.5 + 0.75) / 2)
    assert t.errors["p"]["libero_object"] == 1
    md = render([d])
    # the error row may still become a success or a failure (--retry-errors): provisional
    assert "| p | 50.00\u00a7 | 75.00\u2020\u00a7 | - | - | 62.50*\u2020\u00a7 |" in md
    assert "**finished with 1 error row(s)** (\u2020" in md
    assert "step" in md and "Errors" in md
    # object, seed 1: 1/2 ok and 1 error is 1/3 to 2/3; seed 2 2/2: the cell 66.7 to 83.3
    assert t.bounds("p", "libero_object") == pytest.approx(((1 / 3 + 1) / 2, (2 / 3 + 1) / 2))
    assert "each number with its error rows all failures \u2013 all successes" in md
    assert "| p | 50.00\u201350.00 | 66.67\u201383.33 | - | - | 58.33\u201366.67* |" in md
    recs = json.loads(render([d], fmt="json"))
    sp = [r for r in recs if r["column"] == "libero_spatial" and r["seed"] == 1][0]
    assert (sp["successes"], sp["episodes"]) == (3, 4)
    ob = [r for r in recs if r["column"] == "libero_object" and r["seed"] == "mean"][0]
    assert (ob["rate_errors_failed"], ob["rate_errors_succeeded"]) == pytest.approx((2 / 3, 5 / 6))
    sp = [r for r in recs if r["column"] == "libero_spatial" and r["seed"] == "mean"][0]
    assert "rate_errors_failed" not in sp  # no error rows there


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
    t = [t for t in build_tables(load([d])) if t.title == "LIBERO-Plus"][0]
    for dim, (k, n) in chosen.items():
        assert t.cell("pol", dim) == k / n
    expected_avg = sum(k / n for k, n in chosen.values()) / 7
    assert t.avg("pol") == pytest.approx(expected_avg, abs=1e-12)
    ks = sum(k for k, _ in chosen.values())
    ns = sum(n for _, n in chosen.values())
    assert t.pooled("pol") == (2 * ks, 2 * ns)
    md = render([d])
    assert f"{100 * expected_avg:.2f}" in md and f"{100 * ks / ns:.2f}" in md


def test_latest_row_per_key_wins(tmp_path):
    rows = [row("p", "libero_goal", 1, "", status="error", key="same", error="policy: x"),
            row("p", "libero_goal", 1, 1, key="same")]
    d = write(tmp_path, rows)
    t = build_tables(load([d]))[0]
    assert t.cell("p", "libero_goal") == 1.0 and t.errors["p"]["libero_goal"] == 0


def test_wilson_known_values():
    lo, hi = stats.wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    assert stats.wilson(0, 4)[0] == 0.0
    assert stats.std([0.5, 0.7]) == pytest.approx(0.141421356, abs=1e-8)


def test_report_refuses_missing_path(tmp_path):
    from bench.core.errors import BenchError

    with pytest.raises(BenchError, match="does not exist"):
        render([tmp_path / "nope"])
    with pytest.raises(BenchError, match="no episodes.csv"):
        render([tmp_path])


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
    md = render([d], compare=("A", "B"))
    assert "| camera\u2020 | 6 | 0 | 66.67 | 33.33 | +33.33 |" in md
    assert f"| {stats.mcnemar_p(1, 3):.3g} | 3 | 1 |" in md
    assert stats.mcnemar_p(1, 3) == pytest.approx(0.625)
    from bench.core.errors import BenchError

    with pytest.raises(BenchError, match="no ok rows for policy 'C'"):
        render([d], compare=("A", "C"))


def manifest(n_planned, policy="p", **config):
    return {"n_planned": n_planned, "config": {"policy": policy, "policy_config": {},
                                               "protocol": "openpi", "max_steps": None,
                                               "image_size": 256, "seeds": [42], **config},
            "fingerprint": {"mujoco": "3.3.2", "renderer": "egl"}}


def test_unfinished_run_is_marked_provisional_everywhere(tmp_path):
    rows = [row("p", "libero_goal", 42, 1, dimension=d, plus=True) for d in PLUS_COLS]
    d = write(tmp_path, rows, manifest=manifest(20060, suite="libero_plus",
                                              extra={"prompt_source": "official"}))
    md = render([d], reference="paper")
    assert "/run | p | libero_plus | 42 | 7 / 20060 | 0 | **incomplete** (\u2020) |" in md
    assert "| p | 100.00\u2020\u00a7 | 100.00\u2020\u00a7 |" in md and "| 100.00\u2020\u00a7 | 100.00\u2020\u00a7 |" in md
    assert "| p | measured | 100.00\u2020\u00a7 |" in md  # beside the paper's numbers too
    assert "provisional" in md
    recs = json.loads(render([d], fmt="json"))
    avg = [r for r in recs if r["column"] == "Avg."][0]
    assert avg["rate"] == 1.0 and avg["final"] is False
    # The same rows as a finished run: no mark, final.
    (d / "manifest.json").write_text(json.dumps(manifest(7, suite="libero_plus")))
    md = render([d])
    assert "\u2020" not in md.split("### LIBERO-Plus")[1] and "| 7 / 7 | 0 | complete |" in md
    recs = json.loads(render([d], fmt="json"))
    assert [r for r in recs if r["column"] == "Avg."][0]["final"] is True
    # seed 43's run of the same config has started and written no row yet: seed 42's numbers
    # are not yet the mean over the seeds the user asked for
    write(tmp_path, [], "seed43", manifest(7, suite="libero_plus", seeds=[43]))
    write(tmp_path, [], "other", manifest(7, policy="q", suite="libero_plus", seeds=[43]))
    md = render([d, tmp_path / "seed43", tmp_path / "other"])
    assert "| p | 100.00\u2020\u00a7 |" in md and "/seed43 | p | libero_plus | 43 | 0 / 7" in md
    recs = json.loads(render([d, tmp_path / "seed43"], fmt="json"))
    assert [r for r in recs if r["column"] == "Avg."][0]["final"] is False
    md = render([d, tmp_path / "other"])  # another policy's run: nothing to do with p's
    assert "\u2020" not in md.split("### LIBERO-Plus")[1]
    # matched on the identity the labels use: a protocol default spelled out is the same
    # config, another prompt source or mujoco is not (its rows will get a label of their own)
    write(tmp_path, [], "spelled", manifest(7, suite="libero_plus", seeds=[43], wait_steps=10))
    off = manifest(7, suite="libero_plus", seeds=[43], extra={"prompt_source": "official"})
    write(tmp_path, [], "official", off)
    oldmj = manifest(7, suite="libero_plus", seeds=[43])
    oldmj["fingerprint"]["mujoco"] = "3.1.0"
    write(tmp_path, [], "mujoco", oldmj)
    for name, marked in (("spelled", True), ("official", False), ("mujoco", False)):
        md = render([d, tmp_path / name])
        assert ("| p | 100.00\u2020\u00a7 |" in md) is marked, name
        assert "| -\u2020 |" not in md, name
    # the paired comparison of the same numbers says so too
    for r in rows:
        r["scene_key"] = "scene-" + r["dimension"]
    write(tmp_path, rows, "p42", manifest(7, suite="libero_plus"))
    d = tmp_path / "p42"
    q = [dict(r, policy="q", episode_key=r["episode_key"] + "q") for r in rows]
    write(tmp_path, q, "q42", manifest(7, policy="q", suite="libero_plus"))
    md = render([d, tmp_path / "q42", tmp_path / "seed43"], compare=("p", "q"))
    assert "| camera\u2020 | 1 | 0 |" in md and "has no row yet" in md
    assert "| camera | 1 | 0 |" in render([d, tmp_path / "q42"], compare=("p", "q"))
    # a column without rows has no subset to say (None), beside one with rows (True)
    write(tmp_path, rows[:1], "camera_only", manifest(1, suite="libero_plus"))
    recs = {r["column"]: r["subset"] for r in json.loads(render(
        [tmp_path / "camera_only"], fmt="json")) if r["seed"] == "mean"}
    assert recs["camera"] is True and recs["robot"] is None and recs["Avg."] is True


def test_runs_that_differ_in_config_are_separate_rows_and_copies_are_refused(tmp_path):
    from bench.core.errors import BenchError

    a = [row("p", "libero_spatial", 42, 1, key=f"e{i}") for i in range(4)]
    b = [row("p", "libero_spatial", 42, 0, key=f"e{i}") for i in range(4)]
    write(tmp_path, a, "ckA", manifest(4, policy_config={"checkpoint": "/w/a.pt"}))
    write(tmp_path, b, "ckB", manifest(4, policy_config={"checkpoint": "/w/b.pt"}))
    md = render([tmp_path])
    assert "| p (checkpoint=a.pt) | 100.00\u00a7 |" in md and "| p (checkpoint=b.pt) | 0.00\u00a7 |" in md
    # Runs that differ only in the step limit share episode keys: still never pooled, and the
    # path order does not matter.
    c = tmp_path / "steps"
    write(c, a, "long", manifest(4, max_steps=400))
    write(c, b, "short", manifest(4, max_steps=100))
    for order in ([c / "long", c / "short"], [c / "short", c / "long"]):
        md = render(order)
        assert "| p (max_steps=100) | 0.00\u00a7 |" in md and "| p (max_steps=400) | 100.00\u00a7 |" in md
    # The same run twice (a copy) would double-count: refused.
    write(tmp_path, a, "copy_of_ckA", manifest(4, policy_config={"checkpoint": "/w/a.pt"}))
    with pytest.raises(BenchError, match="is in two run dirs"):
        render([tmp_path / "ckA", tmp_path / "copy_of_ckA"])


def test_libero_avg_is_over_the_four_suites_only(tmp_path):
    rows = [row("p", s, 42, 1) for s in LIBERO_COLS] + [row("p", "libero_90", 42, 0)]
    md = render([write(tmp_path, rows, manifest=manifest(5))])
    assert "| Policy | Spatial | Object | Goal | Long | Avg. | LIBERO-90 |" in md
    assert "| p | 100.00\u00a7 | 100.00\u00a7 | 100.00\u00a7 | 100.00\u00a7 | 100.00\u00a7 | 0.00\u00a7 |" in md


def test_perturbed_columns_are_the_runs_perturbation_specs(tmp_path):
    for name, az, s in (("near", 5, 1), ("far", 60, 0)):
        rows = [row("p", "libero_spatial", 42, s, dimension="camera") for _ in range(2)]
        for r in rows:
            r["variant"] = json.dumps({"camera": {"azimuth": az + 0.1 * row.n}})  # realised
        write(tmp_path, rows, name, manifest(2, perturb=[["camera", {"azimuth": az}]]))
    md = render([tmp_path])
    assert "| Policy | Spatial camera:azimuth=5 | Spatial camera:azimuth=60 |" in md
    assert "| p | 100.0 | 0.0 |" in md


def test_detail_says_what_the_interval_is_and_has_no_std_for_one_seed(tmp_path):
    rows = [row("p", "libero_goal", 42, int(i < 5)) for i in range(20)]
    md = render([write(tmp_path, rows)], detail=True)
    assert "Wilson 95% of the pooled k/n" in md
    assert "| p | Goal | s42: 25.00 (5/20) | - (one seed) | 5 / 20 | 11.2-46.9 | - (one scene) " \
           "| 0 |" in md


def test_detail_interval_resamples_scenes_with_their_seeds(tmp_path):
    """Ten scenes under two seeds whose outcomes agree per scene (as a fixed noise seed makes
    them): 20 episodes but ten independent units. The cell's interval resamples scenes, so it
    is the interval of 5/10 scenes, wider than the Wilson interval of the pooled 10/20; with
    the seeds' outcomes independent it narrows."""
    def rows_of(flip):
        out = []
        for seed in (42, 43):
            for i in range(10):
                s = int(i < 5) if not (flip and seed == 43) else int(i % 2 == 0)
                r = row("p", "libero_goal", seed, s)
                r["init_state"] = str(i)
                out.append(r)
        return out
    md = render([write(tmp_path, rows_of(False), "same")], detail=True)
    line = next(ln for ln in md.splitlines() if ln.startswith("| p | Goal |"))
    cells = [c.strip() for c in line.split("|")]
    assert cells[5] == "10 / 20" and cells[6] == "29.9-70.1"  # Wilson, pooled
    lo, hi = map(float, cells[7].split("-"))
    assert lo <= 20.0 and hi >= 80.0  # five of ten scenes: about 20-80
    est_lo, est_hi = stats.cell_interval([x for x in (1,) * 5 + (0,) * 5] * 2,
                                         list(range(10)) * 2, [42] * 10 + [43] * 10)
    assert (100 * est_lo, 100 * est_hi) == pytest.approx((lo, hi), abs=0.051)
    md2 = render([write(tmp_path, rows_of(True), "apart")], detail=True)
    line2 = next(ln for ln in md2.splitlines() if ln.startswith("| p | Goal |"))
    lo2, hi2 = map(float, line2.split("|")[7].split("-"))
    assert hi2 - lo2 < hi - lo
    # unequal seeds: the interval is of the mean over seeds, which the cell shows
    r = [(1, 0, 42), (1, 1, 42), (1, 2, 42), (1, 3, 42), (0, 0, 43), (0, 1, 43)]
    lo3, hi3 = stats.cell_interval(*zip(*r))
    assert lo3 <= 0.5 <= hi3 and hi3 <= 1.0


@pytest.mark.parametrize("content, match", [
    (b"\x89PNG\r\n\x1a\n", "not a UTF-8 episodes file"),
    (b"episode_key,success,status\nk,1,ok\n", "missing columns"),
    (None, "has success '' on an ok row"),
    (b"", "no episode rows yet"),
])
def test_bad_files_give_one_line_errors(tmp_path, content, match):
    from tests.helpers import run_bench

    d = tmp_path / "run"
    if content is None:
        r = row("p", "libero_goal", 42, 1)
        r["success"] = ""
        write(tmp_path, [r])
    else:
        d.mkdir()
        (d / "episodes.csv").write_bytes(content)
    p = run_bench("report", str(d))
    assert p.returncode == 2 and match in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and p.stdout == ""


def test_compare_mean_over_groups_and_markdown_only(tmp_path):
    """camera: 100 ties; noise: A wins all 10. Pooled +9.1 pp; the unweighted mean over the two
    groups (what Avg. compares) +50.0 pp."""
    from bench.core.errors import BenchError

    rows = []
    for dim, n, xa in (("camera", 100, 0), ("noise", 10, 1)):
        for i in range(n):
            for pol, s in (("A", xa), ("B", 0)):
                r = row(pol, "libero_goal", 42, s, dimension=dim, plus=True)
                r.update(scene_key=f"{dim}{i}", init_state=str(i))
                rows.append(r)
    d = write(tmp_path, rows)
    md = render([d], compare=("A", "B"))
    assert "| all (pooled)\u2020 | 110 | 0 | 9.09 | 0.00 | +9.09 |" in md
    assert "| LIBERO-Plus: mean over the 2 groups (unweighted, as Avg.)\u2020 | 110 | 0 | 50.00 | 0.00 | " \
           "+50.00 | " \
           "[+50.00, +50.00]" in md
    lo_hi = stats.stratified_bootstrap([[(1, 0), (0, 0)], [(1, 1)]])
    assert lo_hi[0] == pytest.approx(0.25) and lo_hi[1] <= 0.25 <= lo_hi[2]
    with pytest.raises(BenchError, match="markdown tables only"):
        render([d], fmt="csv", compare=("A", "B"))


def test_a_version_one_manifest_does_not_record_splits_a_policy(tmp_path):
    """What cannot be shown to be the same is not pooled: an older manifest (or a lost
    policy.json) that does not record a version or file the other records is its own row."""
    new = manifest(1)
    new["fingerprint"]["torch"] = "2.13.0"  # recorded since 0.2; absent from older manifests
    write(tmp_path, [row("p", "libero_spatial", 42, 1)], "old", manifest(1))
    write(tmp_path, [row("p", "libero_object", 42, 0)], "new", new)
    md = render([tmp_path])
    assert "| p (versions.torch=2.13.0) | - | 0.00\u00a7 |" in md
    assert "| p (versions.torch=null) | 100.00\u00a7 | - |" in md
    other = manifest(1)
    other["fingerprint"]["mujoco"] = "3.1.0"  # a version both record, and differs: split
    write(tmp_path, [row("p", "libero_goal", 42, 1)], "other", other)
    md = render([tmp_path])
    assert "| p (versions.mujoco=3.1.0, versions.torch=null) |" in md
    assert "| p (versions.mujoco=3.3.2, versions.torch=null) |" in md


def test_runs_whose_checkpoint_contents_differ_are_separate_rows(tmp_path):
    """Same checkpoint path in both manifests, other weights (policy.json fingerprints)."""
    for name, sha, s in (("v1", "aaaa", 1), ("v2", "bbbb", 0)):
        d = write(tmp_path, [row("p", "libero_spatial", 42, s, key=f"{name}k")], name,
                  manifest(1, policy_config={"checkpoint": "/w/model.pt"}))
        (d / "policy.json").write_text(json.dumps(
            {"name": "p", "files": {"checkpoint": {"size": 10, "sha256_ends": sha}}}))
    md = render([tmp_path])
    assert "| p (versions.file.checkpoint=aaaa) | 100.00\u00a7 |" in md
    assert "| p (versions.file.checkpoint=bbbb) | 0.00\u00a7 |" in md


def test_seeds_over_different_episodes_are_marked_not_averaged_silently(tmp_path):
    """Seed 42 ran tasks 0-1 (1/2), seed 43 only task 0 (0/1): the mean over seeds averages
    unlike sets, so the cell says so and is not final."""
    a = [row("p", "libero_spatial", 42, s) for s in (1, 0)]
    a[1]["task_id"] = 1
    write(tmp_path, a, "s42", manifest(2, seeds=[42]))
    write(tmp_path, [row("p", "libero_spatial", 43, 0)], "s43",
          manifest(1, seeds=[43], tasks=[0]))
    md = render([tmp_path])
    assert "| p | 25.00\u2021\u00a7 | - | - | - | 25.00*\u2021\u00a7 |" in md
    assert "\u2021 its seeds cover different episodes" in md
    recs = json.loads(render([tmp_path], fmt="json"))
    cell = [r for r in recs if r["column"] == "libero_spatial" and r["seed"] == "mean"][0]
    assert cell["final"] is False
    # the same two seeds over the same episodes: no mark
    (tmp_path / "s43" / "episodes.csv").unlink()
    b = [row("p", "libero_spatial", 43, s) for s in (0, 0)]
    b[1]["task_id"] = 1
    write(tmp_path, b, "s43b", manifest(2, seeds=[43]))
    md = render([tmp_path / "s42", tmp_path / "s43b"])
    assert "| p | 25.00\u00a7 | - | - | - | 25.00*\u00a7 |" in md and "\u2021" not in md


def test_protocol_defaults_spelled_out_or_not_are_one_configuration(tmp_path):
    """--wait-steps 10 on openpi is openpi's default: the two runs are one row (two seeds)."""
    write(tmp_path, [row("p", "libero_goal", 42, 1)], "a", manifest(1, wait_steps=10))
    write(tmp_path, [row("p", "libero_goal", 43, 0)], "b", manifest(1, seeds=[43]))
    md = render([tmp_path])
    assert "| p | - | - | 50.00\u00a7 | - | 50.00*\u00a7 |" in md
    write(tmp_path, [row("p", "libero_goal", 44, 0)], "c", manifest(1, seeds=[44], wait_steps=0))
    md = render([tmp_path])
    assert "| p (wait_steps=0) |" in md and "| p (wait_steps=10) |" in md


def test_another_server_behind_one_url_is_another_row(tmp_path):
    """policy.json keeps the server's metadata frame: two run dirs against ws://host:8000 that
    met different models do not pool."""
    for name, seed, model in (("a", 42, "v1"), ("b", 43, "v2")):
        d = write(tmp_path, [row("remote", "libero_goal", seed, 1)], name,
                  manifest(1, policy="remote", seeds=[seed]))
        (d / "policy.json").write_text(json.dumps({"name": "remote", "server": {"model": model}}))
    md = render([tmp_path])
    assert '| remote (server={"model":"v1"}) |' in md and '| remote (server={"model":"v2"}) |' in md


def test_compare_means_are_per_benchmark_over_avgs_columns(tmp_path):
    """LIBERO-90 is not in LIBERO's Avg., and LIBERO and LIBERO-Plus groups are not averaged
    together."""
    rows = []
    for pol, wins in (("A", 1), ("B", 0)):
        for suite in ("libero_spatial", "libero_goal", "libero_90"):
            for i in range(4):
                r = row(pol, suite, 42, wins if suite != "libero_90" else 1 - wins)
                r["scene_key"] = f"{suite}{i}"
                rows.append(r)
        for dim in ("camera", "noise"):
            for i in range(4):
                r = row(pol, "libero_goal", 42, wins, dimension=dim, plus=True)
                r["scene_key"] = f"{dim}{i}"
                rows.append(r)
    md = render([write(tmp_path, rows)], compare=("A", "B"))
    assert "| LIBERO: mean over the 2 groups (unweighted, as Avg.)\u2020 | 8 | 0 | 100.00 | 0.00 | +100.00" in md
    assert "| LIBERO-Plus: mean over the 2 groups (unweighted, as Avg.)\u2020 | 8 | 0 | 100.00 | 0.00 |" in md
    assert "| LIBERO: libero_90\u2020 | 4 | 0 | 0.00 | 100.00 | -100.00 |" in md


def test_the_environment_that_produced_the_rows_is_reported(tmp_path):
    """One line per distinct fingerprint, naming its run dirs; a run without a manifest says
    its environment is unknown. A pipe inside the GL string must not break the table."""
    gl_cpu = "Mesa/X.org | llvmpipe (LLVM 15.0.6, 256 bits) | 4.5 Mesa 22.3.6"
    gl_gpu = "NVIDIA Corporation | NVIDIA H100 80GB HBM3/PCIe/SSE2 | 4.6.0 NVIDIA 550.54"
    for name, gl in (("cpu1", gl_cpu), ("cpu2", gl_cpu), ("gpu", gl_gpu)):
        m = manifest(1)
        m["fingerprint"].update(gl=gl, robosuite="1.4.0")
        write(tmp_path, [row("p", "libero_goal", 42, 1, key=f"e-{name}")], name, m)
    write(tmp_path, [row("q", "libero_goal", 42, 1, key="e-old")], "old")
    md = render([tmp_path / n for n in ("cpu1", "gpu", "cpu2", "old")])
    env = md.split("### Environment (what produced the rows)\n")[1].split("\n\n")[0].splitlines()
    assert env[0] == ("| run dirs | mujoco | robosuite | MUJOCO_GL | "
                      "GL (vendor, renderer, version) |")
    assert all(line.count(" | ") == 4 for line in env[2:])  # escaped pipes: still 5 columns
    cpu = [ln for ln in env if "llvmpipe" in ln]
    assert len(cpu) == 1 and "cpu1" in cpu[0] and "cpu2" in cpu[0] and "gpu" not in cpu[0]
    assert "| 3.3.2 | 1.4.0 | egl | Mesa/X.org \\| llvmpipe" in cpu[0]
    assert [ln for ln in env if "H100" in ln][0].startswith(f"| {tmp_path / 'gpu'} |")
    assert env[-1].endswith(" | no manifest: unknown | no manifest: unknown | "
                            "no manifest: unknown | no manifest: unknown |") and "old" in env[-1]
    # the two renderers also keep p's runs apart in the tables, labelled by the renderer
    assert "| p (versions.gl=llvmpipe (LLVM 15.0.6, 256 bits)) | - | - | 100.00\u00a7 |" in md
    assert "| p (versions.gl=NVIDIA H100 80GB HBM3/PCIe/SSE2) | - | - | 100.00\u00a7 |" in md
    # one renderer, two Mesa builds: the whole string's tail, its pipes made slashes
    m = manifest(1)
    m["fingerprint"].update(gl=gl_cpu.replace("22.3.6", "23.2.1"), robosuite="1.4.0")
    write(tmp_path, [row("p", "libero_goal", 42, 0, key="e-mesa23")], "mesa23", m)
    md = render([tmp_path / "cpu1", tmp_path / "mesa23"])
    table = md.split("### LIBERO success rate")[1].split("\n\n")[0].splitlines()[3:]
    assert [ln.split(" | ")[0] for ln in table] == [
        "| p (versions.gl=...M 15.0.6, 256 bits) / 4.5 Mesa 22.3.6)",
        "| p (versions.gl=...M 15.0.6, 256 bits) / 4.5 Mesa 23.2.1)"]


def test_a_policy_arg_that_names_a_protocol_knob_is_not_hidden_by_it(tmp_path):
    """``--policy-arg wait_steps=30`` (a WAM's own knob, the protocol's default spelled out)
    changes every episode key but not the run's wait_steps: the two runs are two labels, never
    one label counting each scene twice. Two runs the report cannot tell apart (no manifests)
    covering the same scenes are refused, not pooled."""
    from bench.core.errors import BenchError

    def rows_of(tag):
        out = []
        for i in range(4):
            r = row("p", "libero_goal", 42, int(i < 2), key=f"{tag}{i}")
            r["scene_key"] = f"scene{i}"
            out.append(r)
        return out

    plain = manifest(4, wait_steps=30)
    spelled = manifest(4, wait_steps=30)
    spelled["config"]["policy_config"] = {"wait_steps": 30}
    write(tmp_path, rows_of("a"), "plain", plain)
    write(tmp_path, rows_of("b"), "spelled", spelled)
    t = build_tables(load([tmp_path]))[0]
    assert t.policies() == ["p (policy_config.wait_steps=30)", "p (policy_config.wait_steps=null)"]
    for pol in t.policies():
        assert t.counts[pol]["libero_goal"][42] == [2, 4]  # each scene once per label
    write(tmp_path / "bare", rows_of("c"), "one")
    write(tmp_path / "bare", rows_of("d"), "two")
    with pytest.raises(BenchError, match="two runs the report cannot tell apart would be counted "
                                         "twice"):
        load([tmp_path / "bare"])
    write(tmp_path / "copy", rows_of("e"), "one")
    write(tmp_path / "copy", rows_of("e"), "two")
    with pytest.raises(BenchError, match="the same run twice would be counted twice"):
        load([tmp_path / "copy"])


def test_liberoplus_options_split_only_liberoplus_runs(tmp_path):
    """--classification sets the substitute transforms' level: two LIBERO-Plus runs that differ
    in it are two labels. A LIBERO suite's run has no such option, so it keeps the plain name
    beside a LIBERO-Plus run (their rows fill different tables), and --compare finds it."""
    plus = [row("p", "libero_goal", 42, 1, dimension="light", plus=True) for _ in range(2)]
    for i, r in enumerate(plus):
        r["scene_key"] = f"light{i}"
    write(tmp_path, plus, "plus", manifest(2, suite="libero_plus",
                                           extra={"liberoplus_assets": "/data/assets.zip"}))
    lib = [row(pol, "libero_goal", 42, s) for pol, s in (("p", 1), ("q", 0))]
    for i, r in enumerate(lib):
        r["scene_key"] = "g0"
    write(tmp_path, lib[:1], "libero", manifest(1, suite="libero_goal"))
    write(tmp_path, lib[1:], "libero_q", manifest(1, policy="q", suite="libero_goal"))
    md = render([tmp_path], compare=("p", "q"))
    assert "| p | - | - | - | 100.00\u00a7 | - | - | - | 100.00*\u00a7 | 100.00*\u00a7 |" in md  # LIBERO-Plus
    assert "| p | - | - | 100.00\u00a7 | - |" in md and "| q | - | - | 0.00\u00a7 | - |" in md  # LIBERO
    labels = {r["_label"] for r in load([tmp_path])}
    assert labels == {"p", "q"}
    assert "Paired comparison: p - q" in md
    write(tmp_path, plus, "plus_levels", manifest(2, suite="libero_plus", extra={
        "liberoplus_assets": "/data/assets.zip", "classification": "c.json"}))
    labels = {r["_label"] for r in load([tmp_path])}
    assert labels == {"p", "q", "p (classification=false)", "p (classification=true)"}


def test_avg_over_columns_with_different_seeds_is_marked_and_not_final(tmp_path):
    """Spatial over seeds 42 and 43, Goal over 42 only: Avg. would mix a two-seed mean with a
    one-seed rate, so it is marked and not final; Pooled over missing dimensions is marked."""
    rows = [row("p", "libero_spatial", s, 1) for s in (42, 43)] + [row("p", "libero_goal", 42, 0)]
    d = write(tmp_path, rows, "lib", manifest(3, seeds=[42, 43]))
    md = render([d])
    assert "| p | 100.00\u00a7 | - | 0.00\u00a7 | - | 50.00*\u2021\u00a7 |" in md
    assert "\u2021 on Avg.: its columns hold different seeds" in md
    rec = [r for r in json.loads(render([d], fmt="json")) if r["column"] == "Avg."][0]
    assert rec["final"] is False
    plus = [row("p", "libero_goal", 42, 1, dimension=dim, plus=True) for dim in ("camera", "noise")]
    d = write(tmp_path, plus, "plus", manifest(2, suite="libero_plus"))
    md = render([d])
    assert "| p | 100.00\u00a7 | - | - | - | - | 100.00\u00a7 | - | 100.00*\u00a7 | 100.00*\u00a7 |" in md
    assert "\\* Avg. and Pooled over the columns present only." in md


def test_an_attempts_file_is_not_read_as_results(tmp_path):
    from bench.core.errors import BenchError

    d = write(tmp_path, [row("p", "libero_goal", 42, 1)])
    (d / "attempts.csv").write_text((d / "episodes.csv").read_text())
    with pytest.raises(BenchError, match="is not an episodes file"):
        render([d / "attempts.csv"])
    assert "| p |" in render([d / "episodes.csv"])


def test_compare_counts_left_out_scenes_and_marks_provisional_groups(tmp_path):
    """Finished runs: B's error row leaves one camera scene out (and may still be retried, so
    camera is provisional); a noise scene A alone ran is left out too but final."""
    a, b = [], []
    for i, (dim, xa, xb) in enumerate([("camera", 1, 0), ("camera", 1, None), ("noise", 0, 0),
                                       ("noise", 1, 1), ("noise", 1, "-")]):
        ra = row("A", "libero_goal", 42, xa, dimension=dim, plus=True)
        ra["scene_key"] = f"s{i}"
        a.append(ra)
        if xb == "-":
            continue
        rb = row("B", "libero_goal", 42, xb if xb is not None else "",
                 status="ok" if xb is not None else "error", dimension=dim, plus=True,
                 error="" if xb is not None else "step: boom")
        rb["scene_key"] = f"s{i}"
        b.append(rb)
    write(tmp_path, a, "a", manifest(5, policy="A", suite="libero_plus"))
    write(tmp_path, b, "b", manifest(4, policy="B", suite="libero_plus"))
    md = render([tmp_path], compare=("A", "B"))
    assert "| camera\u2020 | 1 | 1 | 100.00 | 0.00 | +100.00 |" in md
    assert "| noise | 2 | 1 | 50.00 | 50.00 | +0.00 |" in md
    assert "| all (pooled)\u2020 | 3 | 2 |" in md
    assert "Left out: scenes with an ok row on one side only" in md


def test_short_chunks_are_counted_in_the_report(tmp_path):
    rows = [row("p", "libero_goal", 42, 1) for _ in range(3)]
    rows[0]["flags"] = "short_chunk"
    rows[1]["flags"] = "broken_rewrite;short_chunk"
    md = render([write(tmp_path, rows)])
    assert "Episodes replanned sooner than their protocol" in md and "| p | 2 |" in md


def test_the_mean_over_seeds_weighs_seeds_equally_not_episodes(tmp_path):
    """Seed 1 3/4, seed 2 1/2 over the same episodes' task: the cell is (0.75 + 0.5) / 2 =
    0.625, where pooling the six episodes would give 4/6."""
    rows = [row("p", "libero_goal", 1, s) for s in (1, 1, 1, 0)]
    rows += [row("p", "libero_goal", 2, s) for s in (1, 0)]
    t = build_tables(load([write(tmp_path, rows, manifest=manifest(
        6, seeds=[1, 2]))]))[0]
    assert t.cell("p", "libero_goal") == pytest.approx(0.625)


def test_a_seed_of_only_error_rows_is_not_read_as_a_like_seed(tmp_path):
    """Camera: seed 42 2/4 ok, seed 43 four error rows; noise: both seeds 1/1. The camera
    cell is seed 42's rate alone beside a two-seed noise cell: the cell itself is marked as
    uneven (its seed 43 covers no episode), as is one of 1 ok row and 3 errors; the per-seed
    records keep seed 43, with its errors."""
    def plus(seed, succ, dim, init, status="ok"):
        r = row("p", "libero_goal", seed, succ, status=status, dimension=dim, plus=True,
                error="policy: boom" if status == "error" else "")
        r["init_state"] = init
        return r
    rows = [plus(42, s, "camera", i) for i, s in enumerate((1, 1, 0, 0))]
    rows += [plus(43, "", "camera", i, status="error") for i in range(4)]
    rows += [plus(s, 1, "noise", 0) for s in (42, 43)]
    d = write(tmp_path, rows, "a", manifest(10, seeds=[42, 43], suite="libero_plus"))
    t = [t for t in build_tables(load([d])) if t.title == "LIBERO-Plus"][0]
    assert t.cell("p", "camera") == 0.5 and not t.final("p")
    assert t.uneven("p", "camera") and not t.uneven("p", "noise")
    md = render([d])
    assert ("| p | 50.00\u2020\u2021\u00a7 | - | - | - | - | 100.00\u00a7 | - | "
            "75.00*\u2020\u2021\u00a7 |") in md
    assert "\u2021 its seeds cover different episodes" in md
    recs = [r for r in json.loads(render([d], fmt="json"))
            if r["table"] == "LIBERO-Plus" and r["column"] == "camera"]
    assert [(r["seed"], r["episodes"], r["errors"], r["final"]) for r in recs[:2]] == [
        (42, 4, 0, False), (43, 0, 4, False)]
    rows = [plus(42, s, "camera", i) for i, s in enumerate((1, 1, 0, 0))]
    rows += [plus(43, 1, "camera", 0)] + [plus(43, "", "camera", i, status="error")
                                          for i in (1, 2, 3)]
    d = write(tmp_path, rows, "b", manifest(8, seeds=[42, 43], suite="libero_plus"))
    t = [t for t in build_tables(load([d])) if t.title == "LIBERO-Plus"][0]
    assert t.uneven("p", "camera") and t.cell("p", "camera") == pytest.approx(0.75)
    assert "or error rows in one seed" in render([d])


def test_compare_says_when_pairs_ran_under_different_protocols(tmp_path):
    """The same scenes under openpi (220 steps) and fastwam (400 steps): paired, but said."""
    rows = []
    for i in range(3):
        for pol, proto, steps in (("A", "openpi", "220"), ("B", "fastwam", "400")):
            r = row(pol, "libero_spatial", 42, i % 2)
            r.update(scene_key=f"s{i}", protocol=proto, max_steps=steps)
            rows.append(r)
    md = render([write(tmp_path, rows)], compare=("A", "B"))
    assert ("**3 of 3 pairs ran under different conditions**: 3 with A at protocol openpi, "
            "220 steps and B at fastwam, 400 steps.") in md
    for r in rows:
        r.update(protocol="openpi", max_steps="220")
    md = render([write(tmp_path, rows, "same")], compare=("A", "B"))
    assert "different conditions" not in md


def test_a_partial_last_line_and_repeated_ok_rows_are_said_not_dropped_unseen(tmp_path, capsys):
    rows = [row("p", "libero_goal", 42, 1, key="a"), row("p", "libero_goal", 42, 0, key="b")]
    d = write(tmp_path, rows)
    with open(d / "episodes.csv", "a") as f:
        f.write("c,p,libero_goal")  # a row being written, or torn by a kill
    t = build_tables(load([d]))[0]
    assert t.cell("p", "libero_goal") == 0.5
    err = capsys.readouterr().err
    assert "ends in a partial line" in err and "not counted" in err
    d = write(tmp_path, rows + [row("p", "libero_goal", 42, 1, key="a")], "twice")
    t = build_tables(load([d]))[0]
    assert t.cell("p", "libero_goal") == 0.5  # a copy of a row is counted once
    err = capsys.readouterr().err
    assert "more than one ok row for 1 episode(s) (first: a), each a copy" in err
    # two outcomes for one episode (a merged file): neither may silently stand for it
    d = write(tmp_path, rows + [row("p", "libero_goal", 42, 0, key="a")], "clash")
    with pytest.raises(BenchError, match="ok rows of different outcomes for 1 episode.*first: a"):
        load([d])


def test_the_paper_reference_rows_are_protocol_mds_and_each_avg_is_its_columns_mean():
    import re

    from bench.reporting.reference import PAPER_LIBERO, PAPER_PLUS
    from tests.helpers import ROOT

    text = " ".join((ROOT / "docs" / "protocol.md").read_text().split())
    num = r"(\d+\.\d+)"
    for table, width in ((PAPER_PLUS, 7), (PAPER_LIBERO, 4)):
        assert len(table) == 4
        for name, (vals, avg) in table.items():
            pat = re.escape(name) + " " + " / ".join([num] * width) + " = " + num
            found = [tuple(map(float, m)) for m in re.findall(pat, text)]
            assert (*vals, avg) in found, (name, found)
            assert sum(vals) / width == pytest.approx(avg, abs=0.006)  # as the paper rounds


def test_the_paired_intervals_resample_a_scenes_seeds_together():
    a, b = [1, 1, 0, 0, 1, 0], [0, 0, 0, 0, 1, 1]
    # without clusters, or one pair per cluster, the numbers of the pairs' bootstrap before
    # clusters existed (computed with f6306a8's stats.py)
    old = (1 / 6, -1 / 3, 2 / 3)
    assert stats.paired_bootstrap(a, b) == pytest.approx(old, abs=1e-12)
    assert stats.paired_bootstrap(a, b, clusters=range(6)) == pytest.approx(old, abs=1e-12)
    assert stats.stratified_bootstrap([[(1, 0), (0, 0), (1, 1)], [(1, 1), (0, 1)]]) == \
        pytest.approx((-1 / 12, -0.5, 1 / 3), abs=1e-12)
    # one scene: nothing to resample, every resample is the estimate
    assert stats.paired_bootstrap(a, b, clusters=["s"] * 6) == pytest.approx((1 / 6,) * 3)
    with pytest.raises(ValueError, match="5 cluster labels for 6 pairs"):
        stats.paired_bootstrap(a, b, clusters=range(5))
    # three scenes of two seeds each, the seeds agreeing: wider than six independent pairs
    a2, b2 = [1, 1, 0, 0, 1, 1], [0, 0, 0, 0, 1, 1]
    _, lo_p, hi_p = stats.paired_bootstrap(a2, b2)
    _, lo_c, hi_c = stats.paired_bootstrap(a2, b2, clusters=["s", "s", "t", "t", "u", "u"])
    assert hi_c - lo_c > hi_p - lo_p
    g = [(1, 0, "s"), (1, 0, "s"), (0, 0, "t")]
    assert stats.stratified_bootstrap([g, g])[0] == pytest.approx(2 / 3)


def test_compare_pairs_a_scene_across_seeds_as_one_unit(tmp_path):
    rows = []
    for seed in (42, 43):
        for i, (x, y) in enumerate([(1, 0), (1, 1), (0, 0)]):
            for pol, s in (("A", x), ("B", y)):
                r = row(pol, "libero_goal", seed, s, dimension="camera", plus=True)
                r.update(scene_key=f"scene{i}-{seed}", init_state=str(i))
                rows.append(r)
    md = render([write(tmp_path, rows)], compare=("A", "B"))
    d, lo, hi = stats.paired_bootstrap([1, 1, 0] * 2, [0, 1, 0] * 2, clusters=[0, 1, 2] * 2)
    assert (lo, hi) != stats.paired_bootstrap([1, 1, 0] * 2, [0, 1, 0] * 2)[1:]
    assert f"| camera\u2020 | 6 | 0 | 66.67 | 33.33 | {100 * d:+.2f} | [{100 * lo:+.2f}, " \
           f"{100 * hi:+.2f}] |" in md
    assert "Intervals resample scenes, a scene's seeds together" in md
    # a variant's transform realises other values per seed (the variant column): still one scene
    for r in rows:
        r["variant"] = f'{{"light": {{"seed": {r["seed"]}}}}}'
    assert f"[{100 * lo:+.2f}, {100 * hi:+.2f}] |" in render(
        [write(tmp_path, rows, "realised")], compare=("A", "B"))
    # one scene under two seeds: no interval to give
    one = [r for r in rows if r["init_state"] == "0"]
    assert "| camera\u2020 | 2 | 0 | 100.00 | 0.00 | +100.00 | - (one scene) |" in render(
        [write(tmp_path, one, "one")], compare=("A", "B"))


def test_compare_weights_seeds_as_the_report_does(tmp_path):
    """Seed 42 ran four scenes, seed 43 two of them (a shorter run). The report's cell is the
    mean of the per-seed rates, and so is compare's: A 42: 4/4, 43: 0/2 -> 50.0 (pooled 66.7);
    B 0 everywhere. Its Avg. difference over two dimensions is the mean of the two cells'."""
    rows = []
    for dim, a42, a43 in (("camera", [1, 1, 1, 1], [0, 0]), ("noise", [1, 0, 0, 0], [1, 1])):
        for seed, xs in ((42, a42), (43, a43)):
            for i, x in enumerate(xs):
                for pol, s in (("A", x), ("B", 0)):
                    r = row(pol, "libero_goal", seed, s, dimension=dim, plus=True)
                    r.update(scene_key=f"{dim}{i}-{seed}", init_state=str(i))
                    rows.append(r)
    d = write(tmp_path, rows)
    md = render([d], compare=("A", "B"))
    t = next(t for t in build_tables(load([d])) if t.title == "LIBERO-Plus")
    label = next(p for p in t.policies() if p.startswith("A"))
    assert t.cell(label, "camera") == pytest.approx(0.5)
    assert t.cell(label, "noise") == pytest.approx(0.625)
    assert "| camera\u2020 | 6 | 0 | 50.00 | 0.00 | +50.00 |" in md
    assert "| noise\u2020 | 6 | 0 | 62.50 | 0.00 | +62.50 |" in md
    assert "as Avg.)\u2020 | 12 | 0 | 56.25 | 0.00 | +56.25 |" in md  # (50 + 62.5) / 2
    assert "| all (pooled)\u2020 | 12 | 0 | 58.33 | 0.00 | +58.33 |" in md  # 7 / 12, pooled
    # the interval resamples scenes and averages each resample's seeds the same way
    a = [1, 1, 1, 1, 0, 0]
    seeds = [42] * 4 + [43] * 2
    clusters = [0, 1, 2, 3, 0, 1]
    est, lo, hi = stats.paired_bootstrap(a, [0] * 6, clusters=clusters, seeds=seeds)
    assert est == pytest.approx(0.5) and lo <= 0.5 <= hi
    assert stats.paired_bootstrap(a, [0] * 6, clusters=clusters)[0] == pytest.approx(4 / 6)
    assert stats.seed_mean(a, seeds) == pytest.approx(0.5)
    # every scene under both seeds: the same numbers as pooling, interval included
    even = [1, 0, 1, 1, 0, 0]
    seeded = stats.paired_bootstrap(even, [0] * 6, clusters=[0, 1, 2] * 2,
                                    seeds=[42] * 3 + [43] * 3)
    assert seeded == stats.paired_bootstrap(even, [0] * 6, clusters=[0, 1, 2] * 2)


def test_the_protocol_sizes_behind_the_subset_mark_are_the_official_lists():
    """§ compares a cell with these: every official LIBERO-Plus variant per dimension, every
    task's 50 init states per LIBERO suite."""
    import collections

    from bench.sim.libero import suite_tasks
    from bench.suites.liberoplus import variants

    assert dict(collections.Counter(v["dimension"] for v in variants())) == \
        PLUS_FULL and sum(PLUS_FULL.values()) == 10030
    assert {s: 50 * len(suite_tasks(s)) for s in LIBERO_FULL} == LIBERO_FULL


def test_a_full_suite_has_no_subset_mark_and_one_init_state_short_has(tmp_path):
    rows = []
    for t in range(10):
        for i in range(50):
            r = row("p", "libero_goal", 42, int(i < 40))
            r.update(task_id=t, task_name=f"task{t}", init_state=i)
            rows.append(r)
    md = render([write(tmp_path, rows, "full", manifest(500))])
    assert "| p | - | - | 80.00 | - | 80.00* |" in md and "\u00a7" not in md
    rec = [r for r in json.loads(render([tmp_path / "full"], fmt="json"))
           if r["column"] == "libero_goal" and r["seed"] == "mean"][0]
    assert rec["subset"] is False and rec["final"] is True
    md = render([write(tmp_path, rows[:-1], "short", manifest(499))])
    assert "| p | - | - | 80.16\u00a7 | - | 80.16*\u00a7 |" in md


def test_a_folder_or_manifest_it_cannot_read_is_an_error_not_left_out(tmp_path):
    """`bench report results/` over a run dir it cannot read must not print a table of the
    others as if that were all the rows."""
    import subprocess

    from tests.helpers import as_unprivileged, bench_cmd

    write(tmp_path / "all", [row("p", "libero_goal", 42, 1)], name="a")
    b = write(tmp_path / "all", [row("p", "libero_goal", 42, 0)], name="b")
    c = write(tmp_path, [row("p", "libero_goal", 42, 0)], name="c", manifest=manifest(1))
    try:
        b.chmod(0)
        (c / "manifest.json").chmod(0)
        for target, what in [(tmp_path / "all", b), (b, b), (b / "episodes.csv", b / "episodes.csv"),
                             (c, c / "manifest.json")]:
            p = subprocess.run(as_unprivileged(bench_cmd("report", str(target))),
                               capture_output=True, text=True, timeout=120)
            assert p.returncode == 2 and p.stdout == "", (target, p.stdout, p.stderr)
            assert p.stderr.strip() == f"error: {what} cannot be read (Permission denied); " + (
                "give this user read access or leave " +
                ("the run dir out" if what.name == "manifest.json" else
                 "it out of the report (pass the run dirs themselves)"))
    finally:
        b.chmod(0o755)
        (c / "manifest.json").chmod(0o644)


@pytest.mark.parametrize("edit", [{"protocol": ["openpi"]}, {"extra": "dimensions=camera"},
                                  {"perturb": [["camera"]]}, {"seeds": ["42"]}])
def test_a_manifest_with_fields_of_the_wrong_type_is_one_line(tmp_path, edit):
    from tests.helpers import run_bench

    m = manifest(1)
    m["config"].update(edit)
    d = write(tmp_path, [row("p", "libero_goal", 42, 1)], manifest=m)
    p = run_bench("report", str(d))
    assert p.returncode == 2 and "is not a manifest written by `bench run`" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr


def test_reference_marks_libero_plus_rows_prompted_otherwise_than_upstream(tmp_path):
    """The paper's LIBERO-Plus rows ran upstream's prompts (task.language, tag and all); a run
    on the default clean prompts is labelled as such beside them, one on official ones is not."""
    clean = write(tmp_path, [row("fastwam", "libero_goal", 42, 1, dimension="camera", plus=True)],
                  name="clean", manifest=manifest(1, policy="fastwam", suite="libero_plus",
                                                  extra={}))
    official = write(tmp_path, [row("dreamwam", "libero_goal", 42, 1, dimension="camera",
                                    plus=True)],
                     name="official", manifest=manifest(1, policy="dreamwam", suite="libero_plus",
                                                        extra={"prompt_source": "official"}))
    text = render([clean, official], reference="paper")
    assert "| fastwam | measured, clean prompts \u00b6 |" in text
    assert "| dreamwam | measured |" in text
    assert "rerun with `--prompt-source official`" in text
    only_official = render([official], reference="paper")
    assert "\u00b6" not in only_official
