"""The csv report is safe to open in a spreadsheet: a foreign run dir's text that a spreadsheet
would run as a formula is written as text (OWASP's CSV injection rule), numbers stay numbers."""

import csv
import io
import json

import pytest

from bench.execution.rundir import RunDir
from bench.reporting.records import spreadsheet_safe
from bench.reporting.render import render

FORMULA = '=HYPERLINK("http://x","y")'


def run_dir(path, policy, successes):
    """A finished run dir written as `bench run` writes one: manifest, then one row per
    episode."""
    rd = RunDir(path)
    rd.open({"policy": policy, "suite": "libero_goal", "protocol": "openpi", "seeds": [42]},
            {"n_planned": len(successes), "fingerprint": {"mujoco": "3.3.2"}})
    for i, s in enumerate(successes):
        rd.append({"episode_key": f"{policy}-{i}", "policy": policy, "suite": "libero_goal",
                   "task_suite": "libero_goal", "task_id": i, "dimension": "clean", "seed": 42,
                   "success": s, "status": "ok", "steps": 3})
    rd.close()
    return path


def test_a_policy_name_that_is_a_formula_is_written_as_text(tmp_path):
    for name, policy in (("a", FORMULA), ("b", "@SUM(1+1)"), ("c", "-0.05")):
        run_dir(tmp_path / name, policy, [1, 0])
    out = render([tmp_path], fmt="csv")
    recs = list(csv.DictReader(io.StringIO(out)))
    policies = {r["policy"] for r in recs}
    # text a spreadsheet would evaluate gets a leading quote; text that is a plain number
    # (a negative one included) reads as that number and is left alone
    assert policies == {"'" + FORMULA, "'@SUM(1+1)", "-0.05"}
    assert not any(v.startswith(("=", "+", "@")) for r in recs for v in r.values())
    means = [r for r in recs if r["seed"] == "mean" and r["column"] == "libero_goal"]
    assert [float(r["rate"]) for r in means] == [0.5, 0.5, 0.5]
    assert {r["episodes"] for r in recs if r["seed"] == "42"} == {"2"}
    # json and markdown are not opened as spreadsheets: the names there are as recorded
    assert {r["policy"] for r in json.loads(render([tmp_path], fmt="json"))} == {
        FORMULA, "@SUM(1+1)", "-0.05"}
    assert f"| {FORMULA} | - | - | 50.00§ |" in render([tmp_path])


@pytest.mark.parametrize("value, safe", [
    ("=1+1", "'=1+1"), ("+1+cmd", "'+1+cmd"), ("-2+3", "'-2+3"), ("@A1", "'@A1"),
    ("\t=1", "'\t=1"), ("\r=1", "'\r=1"), ("-inf", "'-inf"), ("-", "'-"),
    ("-0.05", "-0.05"), ("+1e-3", "+1e-3"), ("-.5", "-.5"), ("p=1", "p=1"), ("", ""),
    (-0.05, -0.05), (0, 0), (None, None), (True, True)])
def test_only_text_that_is_not_a_plain_number_is_escaped(value, safe):
    assert spreadsheet_safe(value) == safe
