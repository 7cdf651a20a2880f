"""Shared helpers for tests that run the real `bench` CLI in a subprocess."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "fixtures"
# Small, fast episodes on the real simulator.
FAST = ["--image-size", "64", "--max-steps", "6", "--wait-steps", "2", "--quiet"]


def as_unprivileged(cmd: list[str]) -> list[str]:
    """root reads and writes mode-000/555 files anyway: drop the capabilities that let it
    (util-linux setpriv), so a permission test means the same as root and as a user."""
    return (["setpriv", "--bounding-set=-dac_override,-dac_read_search"] if os.geteuid() == 0
            else []) + cmd


def bench_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "bench.cli", *args]


def run_bench(*args: str, timeout: float = 300, check: bool = False) -> subprocess.CompletedProcess:
    proc = subprocess.run(bench_cmd(*args), capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT, env=dict(os.environ))
    if check and proc.returncode != 0:
        raise AssertionError(f"bench {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}")
    return proc


def rows(run_dir) -> list[dict]:
    p = Path(run_dir) / "episodes.csv"
    with open(p, newline="") as f:
        return list(csv.DictReader(f))


def wait_for_rows(run_dir, n: int, timeout: float = 240) -> None:
    p = Path(run_dir) / "episodes.csv"
    t0 = time.time()
    while time.time() - t0 < timeout:
        if p.is_file() and p.read_text().count("\n") >= n + 1:
            return
        time.sleep(0.2)
    raise AssertionError(f"{p} did not reach {n} rows in {timeout} s")


def assert_all_ok_with_init0_retried(run_dir, n: int) -> None:
    """Every one of init states 0..n-1 has an ok row, and init state 0 (the one a fault hit)
    succeeded on its second attempt: a fault cost exactly its own episode, once."""
    rs = rows(run_dir)
    assert sorted(int(r["init_state"]) for r in rs) == list(range(n))
    assert all(r["status"] == "ok" for r in rs)
    assert [r["attempt"] for r in rs if r["init_state"] == "0"] == ["2"]


def official_classification() -> dict:
    """Upstream LIBERO-Plus's task_classification.json, rebuilt byte for byte from the compact
    fixture and the variant names of the installed task list (its sha256 is checked)."""
    import hashlib
    import json

    from bench.suites import liberoplus as lp

    compact = json.loads((FIXTURES / "liberoplus" / "classification.json").read_text())
    names: dict[str, list[str]] = {}
    for v in lp.variants():
        names.setdefault(v["task_suite"], []).append(v["name"])
    out = {}
    for suite, codes in compact["suites"].items():
        assert len(codes) == 2 * len(names[suite]), suite
        out[suite] = [{"id": i + 1, "name": name,
                       "category": compact["categories"][codes[2 * i]],
                       "difficulty_level": int(codes[2 * i + 1]) or None}
                      for i, name in enumerate(names[suite])]
    digest = hashlib.sha256(json.dumps(out, indent=2).encode()).hexdigest()
    assert digest == compact["sha256"], "the rebuilt classification is not upstream's file"
    return out


def write_official_classification(path: Path) -> Path:
    """The rebuilt upstream file at ``path`` (what a user passes as --classification)."""
    import json

    path.write_text(json.dumps(official_classification(), indent=2))
    return path
