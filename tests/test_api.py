"""bench.api: the library entry points hold every check the CLI makes, and give what the CLI
gives."""

from __future__ import annotations

import pytest

from bench import api
from bench.core.errors import BenchError
from tests.helpers import rows, run_bench

TINY = dict(tasks=[0], episodes_per_task=2, image_size=64, max_steps=6, wait_steps=2)


def test_plan_is_the_clis_plan_and_options_are_typed():
    specs = api.plan("noop", "libero_plus", task_suites="libero_spatial", dimensions="camera",
                     limit=3)
    assert [s.dimension for s in specs] == ["camera"] * 3
    cfg = api.config("noop", "libero_plus", task_suites=["libero_long"], sample=40)
    assert cfg.options.task_suites == ("libero_10",) and cfg.options.prompt_source == "official"
    assert cfg.as_dict()["extra"]["task_suites"] == "libero_10"
    p = run_bench("list", "--suite", "libero_plus", "--task-suites", "libero_spatial",
                  "--dimensions", "camera", check=True)
    assert "| libero_spatial | 376 | 0 | 0 | 0 | 0 | 0 | 0 | 376 |" in p.stdout
    assert api.describe("libero_plus", task_suites="libero_spatial", dimensions="camera") \
        == p.stdout.strip()


@pytest.mark.parametrize("kw, msg", [
    (dict(suite="libero_spatial", levels="1-2"),
     "--levels applies to --suite libero_plus_sweep only, not libero_spatial"),
    (dict(suite="libero_plus", episodes_per_task=3), "--episodes-per-task does not apply"),
    (dict(suite="libero_spatl"), "is not a suite (did you mean libero_spatial?)"),
    (dict(suite="libero_plus", dimensions="camra"), "--dimensions: unknown ['camra']"),
    (dict(suite="libero_plus", prompt_source="verbatim"), "--prompt-source must be one of"),
    (dict(suite="libero_spatial", seeds=2, seed_list=[1, 2]), "give --seeds N or --seed-list"),
    (dict(suite="libero_spatial", workers=0), "--workers and --envs-per-worker must be >= 1"),
    (dict(suite="libero_spatial", episode_timeout=float("nan")), "--episode-timeout must be"),
    (dict(suite="libero_spatial", shard="2/2"), "--shard must be I/N"),
    (dict(suite="libero_spatial", policy_args=["gain=1"]), "policy 'noop' takes no 'gain'"),
    (dict(suite="libero_spatial", bogus=1), "unknown suite option 'bogus'"),
])
def test_a_python_caller_gets_the_same_one_line_errors(tmp_path, kw, msg):
    suite = kw.pop("suite")
    with pytest.raises(BenchError) as e:
        api.run("noop", suite, out=str(tmp_path / "r"), **kw)
    assert msg in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "r").exists()


def test_run_and_report_in_process_match_the_cli(tmp_path):
    out = tmp_path / "api"
    summary = api.run("noop", "libero_spatial", out=str(out), quiet=True, **TINY)
    assert (summary.ran, summary.ok, summary.errors) == (2, 2, 0)
    cli = tmp_path / "cli"
    run_bench("run", "--policy", "noop", "--suite", "libero_spatial", "--tasks", "0",
              "--episodes-per-task", "2", "--image-size", "64", "--max-steps", "6",
              "--wait-steps", "2", "--quiet", "--out", str(cli), check=True)
    key = lambda rs: sorted((r["episode_key"], r["success"], r["steps"]) for r in rs)  # noqa: E731
    assert key(rows(out)) == key(rows(cli))
    md = api.report([str(out)])
    assert "LIBERO" in md and md + "\n" == run_bench("report", str(out), check=True).stdout
    again = api.run("noop", "libero_spatial", out=str(out), quiet=True, **TINY)
    assert (again.ran, again.skipped) == (0, 2)  # a resume, as the same command on the CLI


def test_a_recorded_command_never_keeps_a_key():
    from bench.cli import redacted

    argv = ["bench", "run", "--policy-arg", "url=ws://h:1,api_key=SECRET,x=1", "--api-key", "K1",
            "--api-key=K2", "--policy-arg", "api_key=K3"]
    out = " ".join(redacted(argv))
    assert not any(k in out for k in ("SECRET", "K1", "K2", "K3")), out
    assert "url=ws://h:1,api_key=<redacted>,x=1" in out and out.count("<redacted>") == 4
