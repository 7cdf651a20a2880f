"""A --sample of the official LIBERO-Plus sweep, end to end on real scenes for two seeds."""

import re

import pytest

from tests.helpers import rows, run_bench

pytestmark = pytest.mark.sim


def test_official_sample_two_seeds_report_compare_reference(tmp_path):
    common = ["run", "--suite", "libero_plus", "--seeds", "2", "--task-suites", "libero_spatial",
              "--sample", "7", "--max-steps", "8", "--wait-steps", "2", "--image-size", "64",
              "--quiet", "--workers", "2"]
    run_bench(*common, "--policy", "random", "--out", str(tmp_path / "random"), check=True,
              timeout=900)
    run_bench(*common, "--policy", "noop", "--out", str(tmp_path / "noop"), check=True,
              timeout=900)
    rs = rows(tmp_path / "random")
    assert len(rs) == 14 and all(r["status"] == "ok" for r in rs)
    assert sorted({r["dimension"] for r in rs}) == sorted(
        ["camera", "robot", "language", "light", "background", "noise", "layout"])
    assert {r["seed"] for r in rs} == {"7", "8"}  # the openpi protocol's seeds
    for r in rs:
        assert r["fidelity"] == ("substitute" if r["dimension"] in ("light", "background") or
                                 "_add_" in r["task_name"] else "exact")
        assert '"camera"' in r["variant"]  # every official variant has the upstream camera pose
        # the official difficulty (or layout level), never a perturbation's own level band
        lay = re.search(r"_level(\d)_sample", r["task_name"])
        assert r["level"] == (r["difficulty"] or (lay.group(1) if lay else "")), r["task_name"]
    rep = run_bench("report", str(tmp_path), "--compare", "random", "noop", "--reference",
                    "paper", check=True).stdout
    assert "| Policy | Cam. | Robot | Lang. | Light | Bg. | Noise | Layout | Avg. | Pooled |" in rep
    assert "| random | 0.00\u00a7 |" in rep and "substitute share" in rep
    assert "Paired comparison: random - noop" in rep and "| all (pooled) | 14 | 0 |" in rep
    assert "*DreamWAM* | *paper (reference)* | *53.78*" in rep
