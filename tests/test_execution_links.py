"""A run dir's files are never written through a symbolic link: a link planted in a run dir
(episodes.csv -> a file elsewhere) would have its target truncated, appended to or overwritten.
The start is refused in one line that names the link, and the target is untouched."""

import json
import os
import stat

import pytest

from bench.core.errors import BenchError
from bench.execution.rundir import RunDir
from tests.helpers import ROOT
from tests.test_execution_rundir040 import COMMAND, copy_fixture, run_in

ROW = {"episode_key": "k0", "policy": "p", "suite": "libero_goal", "status": "ok", "success": 1,
       "seed": 7}


def a_run_dir(path):
    """A run dir with one row, one attempt and a policy.json, as a run leaves it."""
    rd = RunDir(path)
    rd.open({"a": 1}, {"fingerprint": {"mujoco": "3.3.2"}})
    rd.check_policy({"name": "p"})
    rd.append_attempt({**ROW, "status": "error", "error": "step: boom", "success": ""})
    rd.append(ROW)
    rd.close()
    return path


def plant(run_dir, name, tmp_path):
    """Replace ``name`` in the run dir by a link to a file outside (a copy of it, so that what
    the start reads there looks right; for a lock, someone's file); returns the file."""
    target = tmp_path / "elsewhere" / f"precious-{name.strip('.')}"
    target.parent.mkdir(exist_ok=True)
    src = run_dir / name
    ok = src.is_file() and src.stat().st_size and not name.startswith(".lock")
    target.write_bytes(src.read_bytes() if ok else b"someone's file\n")
    src.unlink(missing_ok=True)
    os.symlink(target, src)
    return target


def resume(path):
    """What a resumed start does: open, check its policy, write an attempt and a row."""
    rd = RunDir(path)
    try:
        rd.open({"a": 1}, {"fingerprint": {"mujoco": "3.3.2"}})
        rd.check_policy({"name": "p"})
        rd.append_attempt({**ROW, "episode_key": "k1", "status": "error", "error": "x"})
        rd.append({**ROW, "episode_key": "k1"})
    finally:
        rd.close()


@pytest.mark.parametrize("name", ["episodes.csv", ".lock", "manifest.json", "attempts.csv",
                                  "policy.json", ".manifest.lock"])
def test_a_link_in_a_run_dir_is_refused_and_its_target_untouched(tmp_path, name):
    d = a_run_dir(tmp_path / "r")
    target = plant(d, name, tmp_path)
    before = target.read_bytes()
    with pytest.raises(BenchError) as e:
        resume(d)
    msg = str(e.value)
    assert msg.startswith(f"{d / name} is a symbolic link") and "\n" not in msg, msg
    assert "remove the link, or pass a new --out" in msg
    assert target.read_bytes() == before
    assert (d / name).is_symlink()  # refused, not replaced either


def test_a_link_at_a_temp_files_name_is_never_written_through(tmp_path):
    """The manifest's and policy.json's temp files were named by the pid: a link planted there
    in an empty --out was followed and its target truncated. Temp names are unpredictable now,
    and a link at an old-style name is refused like any other."""
    d = tmp_path / "r"
    d.mkdir()
    target = tmp_path / "precious.txt"
    target.write_text("mine\n")
    for name in (f".manifest.json.tmp{os.getpid()}", f".policy.json.tmp{os.getpid()}"):
        os.symlink(target, d / name)
    with pytest.raises(BenchError, match=r"\.tmp\d+ is a symbolic link"):
        RunDir(d).open({"a": 1}, {})
    assert target.read_text() == "mine\n"
    assert not (d / "manifest.json").exists()


def test_whole_files_are_written_through_unpredictable_temp_files_with_the_usual_mode(
        tmp_path, monkeypatch):
    """mkstemp makes its files 0600; the manifest and policy.json keep the mode a plain write
    gives them (readable by `bench report` under another user, as before)."""
    import tempfile

    made = []
    real = tempfile.mkstemp

    def spy(*a, **k):
        made.append(real(*a, **k))
        return made[-1]
    monkeypatch.setattr(tempfile, "mkstemp", spy)
    d = a_run_dir(tmp_path / "r")
    umask = os.umask(0o022)
    os.umask(umask)
    for name in ("manifest.json", "policy.json"):
        assert stat.S_IMODE((d / name).stat().st_mode) == 0o666 & ~umask
    assert {os.path.dirname(p) for _, p in made} == {str(d)}
    assert not [p for p in os.listdir(d) if ".tmp" in p]  # none left behind
    assert json.loads((d / "policy.json").read_text()) == {"name": "p"}


def test_bench_run_over_a_linked_episodes_csv_is_one_line_and_changes_nothing(tmp_path):
    """The same, through `bench run` resuming a real (0.4.0) run dir."""
    out = tmp_path / "rd"
    copy_fixture(out)
    target = plant(out, "episodes.csv", tmp_path)
    target.write_bytes(target.read_bytes()[:-40])  # a torn last line: repaired, were it followed
    before = target.read_bytes()
    p = run_in(ROOT, *COMMAND, "--out", str(out))
    assert p.returncode != 0
    assert p.stderr.strip().splitlines() == [
        f"error: {out / 'episodes.csv'} is a symbolic link; a run dir's files are never written "
        "through one (that would change the file it points to): remove the link, or pass a new "
        "--out"], p.stderr
    assert target.read_bytes() == before
