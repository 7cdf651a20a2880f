"""The official LIBERO-Plus list: classification, counts, filters, prompts, plan."""

import collections
import dataclasses
import re

import pytest

from bench.suites import liberoplus as lp
from bench.core.errors import BenchError
from bench.suites.config import RunConfig
from bench.suites import plan
from bench.suites.liberoplus import LiberoPlusOptions as Opts
from tests.helpers import ROOT, official_classification, run_bench, write_official_classification


@pytest.fixture(scope="module")
def official():
    return official_classification()


def test_all_10030_dimensions_match_upstream_classification(official):
    vs = lp.variants()
    assert len(vs) == 10030
    for v in vs:
        ref = official[v["task_suite"]][v["id"] - 1]
        assert ref["name"] == v["name"]
        assert lp.CATEGORY[ref["category"]] == v["dimension"], v["name"]


def protocol_table():
    text = (ROOT / "docs" / "protocol.md").read_text()
    out = {}
    for line in text.splitlines():
        m = re.match(r"\| (libero_\w+) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \|", line)
        if m:
            out[m.group(1)] = [int(x) for x in m.groups()[1:]]
    return out


def test_bench_list_equals_protocol_table():
    p = run_bench("list", "--suite", "libero_plus", check=True)
    expected = protocol_table()
    assert len(expected) == 4
    for suite, counts in expected.items():
        assert f"| {suite} | " + " | ".join(map(str, counts)) + " |" in p.stdout
    assert "| all | 1599 | 1550 | 1537 | 1142 | 1076 | 1601 | 1525 | 10030 |" in p.stdout


def test_bench_list_counts_the_sweep_and_refuses_options_of_other_suites():
    p = run_bench("list", "--suite", "libero_plus_sweep", "--tasks", "0", "--levels", "1-2",
                  "--dimensions", "camera,noise", check=True)
    assert "| libero_spatial | 2 | 0 | 0 | 0 | 0 | 2 | 0 | 4 |" in p.stdout
    assert "| all | 8 | 0 | 0 | 0 | 0 | 8 | 0 | 16 |" in p.stdout
    p = run_bench("list", "--suite", "libero_spatial", "--dimensions", "camera")
    assert p.returncode == 2 and "--dimensions applies to --suite libero_plus" in p.stderr
    assert "Traceback" not in p.stderr
    p = run_bench("list", "--tasks", "0-2", "--dimensions", "camera")  # no suite: no plan
    assert p.returncode == 2 and "Traceback" not in p.stderr and p.stdout == ""
    assert "--tasks, --dimensions select a suite's episodes: add --suite NAME" in p.stderr
    assert run_bench("list", "--policies", check=True).stdout.startswith("policies:")


def test_every_variant_has_a_base_libero_task():
    from bench.sim.libero import suite_tasks

    for suite in lp.PLUS_SUITES:
        names = {t.name for t in suite_tasks(suite)}
        assert {v["base"] for v in lp.variants((suite,))} == names


def test_sample_is_stratified_seeded_and_exact():
    vs = lp.variants()
    a = lp.stratified_sample(vs, 100)
    b = lp.stratified_sample(vs, 100)
    assert [v["name"] for v in a] == [v["name"] for v in b] and len(a) == 100
    cells = collections.Counter((v["task_suite"], v["dimension"]) for v in a)
    assert len(cells) == 28 and min(cells.values()) >= 1
    with pytest.raises(BenchError, match="smaller than the 28"):
        lp.stratified_sample(vs, 10)
    with pytest.raises(BenchError, match=f"more than the {len(vs)} variants"):
        lp.stratified_sample(vs, len(vs) + 1)
    assert len(lp.stratified_sample(vs, len(vs))) == len(vs)
    # every n from the number of cells up: exactly n (small cells beside a large one made the
    # one-per-cell floor overshoot), never more than a cell holds
    for n in (28, 29, 30, 40, 57, 100, 1000):
        s = lp.stratified_sample(vs, n)
        assert len(s) == n and len({(v["task_suite"], v["dimension"]) for v in s}) == 28
    skewed = [{"task_suite": "s", "dimension": "big", "name": f"b{i}"} for i in range(97)] + [
        {"task_suite": "s", "dimension": f"small{i}", "name": f"s{i}"} for i in range(3)]
    for n in range(4, 101):
        s = lp.stratified_sample(skewed, n)
        assert len(s) == n and len({v["dimension"] for v in s}) == 4, n


def test_filters(official, tmp_path):
    vs = lp.select(Opts(dimensions="noise,camera", task_suites="libero_goal"))
    assert len(vs) == 379 + 408
    cls = write_official_classification(tmp_path / "task_classification.json")
    vs = lp.select(Opts(classification=str(cls), difficulty="5", dimensions="robot"))
    ref = [e for s in official.values() for e in s
           if e["category"] == "Robot Initial States" and e["difficulty_level"] == 5]
    assert len(vs) == len(ref) and all(v["difficulty"] == 5 for v in vs)
    assert len(lp.select(Opts(limit=7))) == 7
    with pytest.raises(BenchError, match="needs --classification"):
        lp.select(Opts(difficulty="1"))
    with pytest.raises(BenchError, match="unknown"):
        lp.select(Opts(dimensions="camra"))


def test_prompts_and_broken_rewrite_flag():
    cfg = RunConfig(policy="noop", suite="libero_plus",
                    options=Opts(task_suites="libero_10", dimensions="language"))
    specs = {s.variant["id"]: s for s in plan(cfg)}
    broken = specs[1401]
    assert broken.flags == "broken_rewrite"
    assert broken.instruction.startswith("here are 20 variations of the given instruction")
    assert sum(1 for s in specs.values() if s.flags) == 1
    opts = Opts(task_suites="libero_spatial", dimensions="noise", limit=1, prompt_source="clean")
    clean = plan(RunConfig(policy="noop", suite="libero_plus", options=opts))[0]
    official = plan(RunConfig(policy="noop", suite="libero_plus",
                              options=dataclasses.replace(opts, prompt_source="official")))[0]
    # the published condition is the default
    default = plan(RunConfig(policy="noop", suite="libero_plus", options=Opts(
        task_suites="libero_spatial", dimensions="noise", limit=1)))[0]
    assert default.instruction == official.instruction
    assert Opts().prompt_source == "official" and Opts().liberoplus_noise == "current"
    assert "noise" not in clean.instruction and "view" not in clean.instruction
    assert official.instruction.startswith(clean.instruction.split(" ")[0])
    assert re.search(r"view 0 0 100 0 0 initstate 0 noise \d+$", official.instruction)
    assert clean.episode_key != official.episode_key or clean.instruction != official.instruction


def test_variant_realisation():
    cfg = RunConfig(policy="noop", suite="libero_plus", seeds=(1, 2))
    specs = plan(cfg)
    assert len(specs) == 20060 and len({s.episode_key for s in specs}) == 20060
    by = collections.defaultdict(list)
    for s in specs:
        by[s.dimension].append(s)
    robot = by["robot"][0]
    names = dict(robot.perturbations)
    assert names["robot"]["mode"] == "liberoplus" and 1 <= names["robot"]["index"] <= 500
    assert all(s.fidelity == "exact" for d in ("camera", "robot", "language", "noise")
               for s in by[d])
    assert all(s.fidelity == "substitute" for d in ("light", "background") for s in by[d])
    lay = [s for s in by["layout"] if "_level" in s.task_name]
    n_level = sum(1 for v in lp.variants() if "layout_level" in v)
    assert n_level == 696 and len(lay) == 2 * n_level and all(s.fidelity == "exact" for s in lay)
    assert all(s.scene.endswith(s.task_name + ".bddl") and s.init_states_file.endswith(".pruned_init")
               for s in lay)
    # In-place variants reuse the base scene: few scenes for many episodes.
    inplace = [s for s in specs if s.dimension in ("camera", "robot", "noise", "language")]
    assert len({s.scene for s in inplace}) == 40


def test_perturb_is_refused_for_the_liberoplus_suites():
    for suite in ("libero_plus", "libero_plus_sweep"):
        with pytest.raises(BenchError, match="--perturb does not apply"):
            plan(RunConfig(policy="noop", suite=suite, perturb=(("noise", {"level": 5}),)))


def test_tasks_selects_base_tasks_before_the_sample(tmp_path):
    from bench.sim.libero import suite_tasks

    names = {s: {t.task_id: t.name for t in suite_tasks(s)} for s in lp.PLUS_SUITES}
    vs = lp.select(Opts(task_suites="libero_spatial,libero_goal"), tasks=(0, 3))
    assert vs and {v["base"] for v in vs} == {names[s][i] for s in ("libero_spatial", "libero_goal")
                                               for i in (0, 3)}
    everything = lp.select(Opts(task_suites="libero_spatial,libero_goal"))
    assert len(vs) == sum(v["base"] in {names[v["task_suite"]][0], names[v["task_suite"]][3]}
                          for v in everything)
    # the sample is drawn from task 0's variants, so every dimension keeps a share of them
    sample = lp.select(Opts(task_suites="libero_spatial", sample=20), tasks=(0,))
    assert len(sample) == 20 and {v["base"] for v in sample} == {names["libero_spatial"][0]}
    assert len({v["dimension"] for v in sample}) == 7
    specs = plan(RunConfig(policy="noop", suite="libero_plus", tasks=(2,),
                           options=Opts(task_suites="libero_object", dimensions="camera")))
    assert specs and {s.task_id for s in specs} == {2}
    with pytest.raises(BenchError, match=r"--tasks \[10\] out of range"):
        lp.select(Opts(task_suites="libero_spatial"), tasks=(0, 10))
    n = len(lp.select(Opts(task_suites="libero_spatial"), tasks=(1,)))
    p = run_bench("list", "--suite", "libero_plus", "--task-suites", "libero_spatial", "--tasks",
                  "1", check=True)
    assert p.stdout.strip().splitlines()[-1].endswith(f"| {n} |") and n < 2402 / 5
    out = tmp_path / "run"
    for suite, msg in (("libero_plus", "--tasks [12] out of range for LIBERO-Plus base tasks"),
                       ("libero_plus_sweep", "--tasks [12] out of range for libero_spatial")):
        p = run_bench("run", "--policy", "noop", "--suite", suite, "--tasks", "12",
                      "--out", str(out))
        assert p.returncode != 0 and msg in p.stderr and "Traceback" not in p.stderr
        assert not out.exists()


def test_task_suites_are_read_as_suite_names_are_and_only_liberoplus_ones():
    from bench.suites.sweep import SweepOptions

    def extra(suite="libero_plus", **kw):
        return (Opts if suite == "libero_plus" else SweepOptions)(**kw).as_extra()

    assert extra(task_suites="libero_spatial, libero_long")["task_suites"] == \
        "libero_spatial,libero_10"
    assert extra(task_suites="libero_goal")["task_suites"] == "libero_goal"
    for bad, msg in (("libero_90", "libero_90 is not a LIBERO-Plus suite"),
                     ("libero_10,libero_long", "lists libero_10 more than once")):
        with pytest.raises(BenchError, match=re.escape(msg)):
            extra(task_suites=bad)
    # the sweep's names stay as given (its run dirs' configs hold them so)
    assert extra("libero_plus_sweep", task_suites="libero_long")["task_suites"] == "libero_long"
