"""A run dir written by libero-bench 0.4.0 resumes under this version with no episode rerun.

tests/fixtures/rundir-0.4.0 is what 0.4.0 wrote for ``COMMAND`` (with ``--out``): its
episodes.csv, attempts.csv, manifest.json and policy.json as they were (its lock files left
out); default_out.txt is the dir 0.4.0 chose for the same command without ``--out``.
"""

import json
import os
import shutil
import subprocess
from pathlib import Path

from tests.helpers import FIXTURES, ROOT, bench_cmd

FIXTURE = FIXTURES / "rundir-0.4.0"
RUN_FILES = ("episodes.csv", "attempts.csv", "manifest.json", "policy.json")
COMMAND = ["run", "--policy", "noop", "--suite", "libero_spatial", "--tasks", "0",
           "--episodes-per-task", "2", "--max-steps", "6", "--wait-steps", "2",
           "--image-size", "64", "--quiet"]
RESUMED = "done: 0 episodes run (2 already finished of 2 planned)"


def copy_fixture(dest: Path) -> dict:
    """The 0.4.0 run dir at ``dest``; returns what the copy's files hold.

    The manifest's fingerprint holds the package versions, Python minor version and renderer of
    the machine that wrote it, and a resume refuses another environment: the values of the
    fingerprint keys this machine also records are set to this machine's (only where they
    differ; on the machine that wrote the fixture, none). The GL string is left as it was: it is
    compared only once a worker starts, and nothing is left to run. The config, the keys, the
    rows and everything else stay 0.4.0's."""
    from bench.core.provenance import fingerprint

    dest.mkdir(parents=True)
    for name in RUN_FILES:
        shutil.copyfile(FIXTURE / name, dest / name)
    manifest = json.loads((dest / "manifest.json").read_text())
    here = fingerprint()
    old = manifest["fingerprint"]
    changed = {k: here[k] for k in set(old) & set(here) if old[k] != here[k]}
    if changed:
        old.update(changed)
        (dest / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True,
                                                       default=str))
    return {name: (dest / name).read_bytes() for name in RUN_FILES}


def run_in(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    return subprocess.run(bench_cmd(*args), capture_output=True, text=True, timeout=300,
                          cwd=cwd, env=env)


def split_header(data: bytes) -> tuple[bytes, bytes]:
    header, _, rows = data.partition(b"\n")
    return header, rows


def test_a_040_run_dir_resumes_with_no_episode_rerun(tmp_path):
    """Nothing is rerun; the rows files gain this version's header (the columns 0.4.0 did not
    write appended), every byte of their rows as 0.4.0 wrote it; the rows read back with the
    new fields empty, and the report reads them."""
    from bench.execution.rows import COLUMNS, read_rows

    out = tmp_path / "rd040"
    before = copy_fixture(out)
    old_header = split_header(before["episodes.csv"])[0].decode().split(",")
    assert len(old_header) < len(COLUMNS) and old_header == COLUMNS[:len(old_header)]
    p = run_in(ROOT, *COMMAND, "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert RESUMED in p.stderr, p.stderr
    assert "episodes.csv was written by an older version" in p.stderr, p.stderr
    after = {name: (out / name).read_bytes() for name in RUN_FILES}
    for name in ("episodes.csv", "attempts.csv"):
        header, rows = split_header(after[name])
        assert header.decode() == ",".join(COLUMNS), name
        assert rows == split_header(before[name])[1] == \
            split_header((FIXTURE / name).read_bytes())[1], name
    # nothing ran: no resume record, no new policy.json
    assert {k: v for k, v in after.items() if not k.endswith(".csv")} == \
        {k: v for k, v in before.items() if not k.endswith(".csv")}
    old = read_rows(FIXTURE / "episodes.csv")
    new = read_rows(out / "episodes.csv")
    added = COLUMNS[len(old_header):]
    assert [{k: r[k] for k in old_header} for r in new] == \
        [{k: r[k] for k in old_header} for r in old]
    assert all(r[c] == "" for r in new + old for c in added)
    assert not list(out.glob(".*.tmp*"))  # the upgrade left no temp file
    # a second resume finds the new header and changes nothing
    p = run_in(ROOT, *COMMAND, "--out", str(out))
    assert p.returncode == 0 and RESUMED in p.stderr and "older version" not in p.stderr, \
        p.stderr
    assert {name: (out / name).read_bytes() for name in RUN_FILES} == after
    rep = run_in(ROOT, "report", str(out), "--failures")
    assert rep.returncode == 0, rep.stderr
    # both failures counted, as ending in an unknown way (0.4.0 did not record it), none
    # with goal progress recorded
    assert "| noop | LIBERO | libero_spatial | 2 | 2 | 0 | 0 | 0 | 0 | 2 | 0 | - | - |" \
        in rep.stdout, rep.stdout


def test_the_same_command_without_out_finds_the_040_default_dir(tmp_path):
    """0.4.0 named the default dir by a hash of the config; this version must compute the same
    name, or the same command would start the whole run again in a new dir."""
    name = (FIXTURE / "default_out.txt").read_text().strip()
    before = copy_fixture(tmp_path / name)
    p = run_in(tmp_path, *COMMAND)
    assert p.returncode == 0, p.stderr
    assert f"run dir: {name}" in p.stderr and RESUMED in p.stderr, p.stderr
    assert sorted(os.listdir(tmp_path / "results")) == [Path(name).name]
    after = (tmp_path / name / "episodes.csv").read_bytes()
    assert split_header(after)[1] == split_header(before["episodes.csv"])[1]
