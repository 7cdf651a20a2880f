"""bench.evaluate: a live policy object evaluated in this process (or, from a factory, on
spawned workers) writes bench run's run dir and rows, resumes, and returns bench report's
records. docs/evaluate.md's examples run as written, on real scenes: a torch MLP evaluated
from a training loop every two steps, a Policy instance, a factory on two workers."""

from __future__ import annotations

import functools
import json
import os
import re
from pathlib import Path

import pytest

import bench
from bench.core.errors import BenchError
from policies.base import Policy
from policies.builtin import NOOP, RandomPolicy
from tests.helpers import ROOT, rows, run_bench

TINY = dict(tasks=[0], episodes_per_task=1, max_steps=2, wait_steps=1, image_size=64,
            quiet=True)


def cli_records(run_dir) -> list[dict]:
    return json.loads(run_bench("report", "--format", "json", str(run_dir), check=True).stdout)


def manifest(run_dir) -> dict:
    return json.loads((Path(run_dir) / "manifest.json").read_text())


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """docs/evaluate.md's python blocks, run in order in one namespace in a fresh folder."""
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "docs" / "evaluate.md").read_text(),
                        re.S)
    assert len(blocks) == 3
    where = tmp_path_factory.mktemp("evaluate-page")
    here = os.getcwd()
    os.chdir(where)
    try:
        ns: dict = {}
        after = []  # the namespace after each block (a later one may rebind a name)
        for i, code in enumerate(blocks):
            exec(compile(code, f"docs/evaluate.md[{i}]", "exec"), ns)  # noqa: S102
            after.append(dict(ns))
    finally:
        os.chdir(here)
    return where, after


def test_a_policy_instance_writes_bench_runs_dir_and_returns_its_report(page):
    where, ns = page[0], page[1][0]
    out = where / "results" / "random-0.5"
    rs = rows(out)
    assert len(rs) == 2 and {r["status"] for r in rs} == {"ok"}
    assert {r["policy"] for r in rs} == {"live:RandomPolicy"}
    assert ns["records"] == cli_records(out)
    assert ns["rate"] == next(r["rate"] for r in ns["records"] if r["seed"] == "mean")
    m = manifest(out)
    assert m["config"]["policy_config"] == {"name": "random-0.5",
                                            "class": "policies.builtin.RandomPolicy"}
    assert m["policy"]["class"] == "policies.builtin.RandomPolicy"
    assert json.loads((out / "policy.json").read_text())["config"]["scale"] == 0.5


def test_a_training_loop_evaluates_each_checkpoint_apart_and_resumes(page):
    where, ns = page[0], page[1][1]
    dirs = {step: where / "results" / "train" / f"step-{step}" for step in (2, 4)}
    assert sorted(ns["results"]) == [2, 4]
    keys = {}
    for step, d in dirs.items():
        rs = rows(d)
        assert len(rs) == 2 and {r["status"] for r in rs} == {"ok"}
        assert {r["policy"] for r in rs} == {"live:act"}
        assert manifest(d)["config"]["policy_config"]["name"] == f"step-{step}"
        # the records returned are bench report's for the same dir
        assert ns["results"][step] == cli_records(d)
        keys[step] = {r["episode_key"] for r in rs}
    assert not keys[2] & keys[4]  # the two checkpoints' rows never share a key
    # a second evaluation into the same dir runs nothing
    before = (dirs[4] / "episodes.csv").read_bytes()
    again = bench.evaluate(ns["act"], name="step-4", out=str(dirs[4]), **ns["EVAL"])
    assert again == ns["results"][4]
    assert (dirs[4] / "episodes.csv").read_bytes() == before
    assert "resumes" not in manifest(dirs[4])
    # one report of both: a row per checkpoint
    joint = {r["policy"] for r in cli_records(where / "results" / "train")}
    assert joint == {"live:act (name=step-2)", "live:act (name=step-4)"}


def test_a_factory_runs_on_spawned_workers_and_resumes_in_process(page):
    where, ns = page[0], page[1][2]
    out = where / "results" / "random-spawned"
    rs = rows(out)
    assert len(rs) == 2 and {r["status"] for r in rs} == {"ok"}
    assert {r["worker"] for r in rs} <= {"0", "1"}
    assert ns["records"] == cli_records(out)
    before = (out / "episodes.csv").read_bytes()
    # the same factory in this process is the same run: nothing is left to run
    again = bench.evaluate(ns["factory"], name="random-0.5-spawned", workers=1, out=str(out),
                           **ns["EVAL"])
    assert again == ns["records"] and (out / "episodes.csv").read_bytes() == before


class PidPolicy(Policy):
    """Holds still; notes the process each call ran in and whether it was closed."""

    name = "pid"
    needs_images = False

    def __init__(self):
        super().__init__()
        self.pids, self.closed = set(), False

    def act(self, obs):
        self.pids.add(os.getpid())
        return [NOOP] * 5

    def close(self):
        self.closed = True


def test_workers_1_runs_the_object_itself_in_this_process(tmp_path):
    policy = PidPolicy()
    out = tmp_path / "pid"
    records = bench.evaluate(policy, name="pid", out=str(out), **TINY)
    assert policy.pids == {os.getpid()} and not policy.closed  # the caller's object, kept open
    (row,) = rows(out)
    assert row["status"] == "ok" and row["steps"] == "2" and row["policy"] == "live:PidPolicy"
    assert manifest(out)["policy"]["class"].endswith("test_evaluate.PidPolicy")
    assert [r["episodes"] for r in records if r["seed"] == 7] == [1]


def _act(obs):
    return [NOOP] * 5


@pytest.mark.parametrize("policy, kw, msg", [
    (PidPolicy(), dict(workers=2), "workers=2 requires a picklable zero-argument factory"),
    (_act, dict(workers=2), "workers=2 requires a picklable zero-argument factory"),
    (lambda: RandomPolicy(), dict(workers=2), "workers=2 requires a picklable factory"),
    ("random", {}, "policy requires a policies.base.Policy instance"),
    (_act, dict(name=""), "name requires a non-empty one-line str"),
    (_act, dict(policy_args=["scale=1"]), "evaluate takes a live policy"),
    (_act, dict(executor="ray"), "executor='ray' takes a registered policy"),
    (_act, dict(suite="libero_spatl"), "is not a suite (did you mean libero_spatial?)"),
    (_act, dict(seeds=[1, 1]), "--seed-list has duplicate seeds"),
    (functools.partial(RandomPolicy, scale=0.5), dict(workers=0), "--workers and"),
])
def test_bad_arguments_are_one_line_errors(tmp_path, policy, kw, msg):
    with pytest.raises(BenchError) as e:
        bench.evaluate(policy, out=str(tmp_path / "r"), **kw)
    assert msg in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "r").exists()
