"""Run files: `bench run --config FILE.toml`, flags over the file, --print-config, and a run
dir's manifest as a run file."""

from __future__ import annotations

import json
import tomllib

from tests.helpers import FAST, rows, run_bench

BASE = ('policy = "noop"\nsuite = "libero_spatial"\ntasks = [0]\nepisodes_per_task = 2\n'
        'image-size = 64\nmax_steps = 6\nwait_steps = 2\nquiet = true\n')


def test_a_run_file_resolves_with_flags_winning_and_prints_back(tmp_path):
    f = tmp_path / "sweep.toml"
    f.write_text(BASE + 'perturb = ["camera:level=2"]\n')
    p = run_bench("run", "--config", str(f), "--max-steps", "4", "--print-config", check=True)
    got = tomllib.loads(p.stdout)
    assert got == {"policy": "noop", "suite": "libero_spatial", "tasks": "0",
                   "episodes_per_task": 2, "image_size": 64, "max_steps": 4, "wait_steps": 2,
                   "quiet": True, "perturb": ["camera:level=2"]}
    again = tmp_path / "resolved.toml"
    again.write_text(p.stdout)  # the printed file is a run file of the same run
    assert run_bench("run", "--config", str(again), "--print-config", check=True).stdout == p.stdout
    assert not (tmp_path / "results").exists()


def test_bad_run_files_are_one_line_errors_naming_the_key(tmp_path):
    f = tmp_path / "bad.toml"
    cases = (('policy = "noop"\nsuite = "libero_spatial"\nepisodez = 2\n', "unknown key 'episodez'"),
             ('policy = "noop"\nsuite = "libero_spatial"\nworkers = "two"\n',
              "workers must be a whole number, got 'two'"),
             ('policy = "noop"\nsuite = "libero_spatial"\nvideo = 1\n', "video must be true or false"),
             ('policy = "noop"\nsuite = "libero_spatial"\nexecutor = "slurm"\n',
              "executor must be one of local, ray"),
             ('policy = "noop"\nsuite = libero_spatial\n', "not valid TOML"),
             ('suite = "libero_spatial"\n', "the following arguments are required: --policy"))
    for text, msg in cases:
        f.write_text(text)
        p = run_bench("run", "--config", str(f), "--out", str(tmp_path / "r"))
        err = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2 and len(err) == 1 and msg in err[0], (text, p.stderr)
        assert "Traceback" not in p.stderr and not (tmp_path / "r").exists()
    p = run_bench("run", "--config", str(tmp_path / "missing.toml"))
    assert p.returncode == 2 and "cannot be read" in p.stderr


def test_a_run_dir_is_recreated_from_its_manifest(tmp_path):
    f = tmp_path / "sweep.toml"
    out = tmp_path / "r"
    f.write_text(BASE + f'out = "{out}"\n')
    run_bench("run", "--config", str(f), check=True)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["run_file"]["episodes_per_task"] == 2 and manifest["run_file"]["out"] == str(out)
    before = (out / "episodes.csv").read_bytes()
    assert len(rows(out)) == 2
    p = run_bench("run", "--config", str(out / "manifest.json"), check=True)
    assert "0 episodes run (2 already finished of 2 planned)" in p.stderr
    assert (out / "episodes.csv").read_bytes() == before
    # the same run from flags alone resumes the same dir: the file changed nothing else
    p = run_bench("run", "--policy", "noop", "--suite", "libero_spatial", "--tasks", "0",
                  "--episodes-per-task", "2", *FAST[:-1], "--out", str(out), check=True)
    assert "0 episodes run" in p.stderr
