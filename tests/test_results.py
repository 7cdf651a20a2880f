"""Run dir: CSV writing, torn-line repair, manifest checks and the lock."""

import json

import pytest

from bench.core.errors import BenchError, SpecMismatch
from bench.execution.rundir import COLUMNS, RunDir, format_row, read_rows


def make_row(i):
    return {"episode_key": f"key{i}", "policy": "p", "suite": "libero_goal", "status": "ok",
            "success": i % 2, "instruction": 'say "hi", then stop', "steps": 3, "seed": 42}


def test_append_read_roundtrip(tmp_path):
    rd = RunDir(tmp_path / "r")
    assert rd.open({"a": 1}, {}) == {}
    for i in range(3):
        rd.append(make_row(i))
    rd.close()
    rows = read_rows(tmp_path / "r" / "episodes.csv")
    assert [r["episode_key"] for r in rows] == ["key0", "key1", "key2"]
    assert rows[0]["instruction"] == 'say "hi", then stop'
    assert list(rows[0]) == COLUMNS


def test_a_resume_that_writes_rows_is_recorded_in_the_manifest(tmp_path):
    """The manifest keeps the first start's command; each later start that writes a row adds
    its own (with its shard and versions) to "resumes"; a start that writes nothing adds none."""
    path = tmp_path / "r"
    first = {"command": ["bench", "run", "--workers", "1"], "versions": {"mujoco": "3.3.2"}}
    rd = RunDir(path)
    rd.open({"a": 1}, first)
    rd.append(make_row(0))
    rd.close()
    m0 = json.loads((path / "manifest.json").read_text())
    assert "resumes" not in m0 and m0["command"] == first["command"]
    rd = RunDir(path)  # everything done, or refused later: no row, no record
    assert set(rd.open({"a": 1}, {**first, "command": ["bench", "run", "--workers", "8"]}))
    rd.close()
    assert json.loads((path / "manifest.json").read_text()) == m0
    again = {"command": ["bench", "run", "--workers", "2", "--retry-errors"],
             "versions": {"mujoco": "3.3.2", "python": "3.11.9"}}
    for shard in ("", "shard1of2"):
        rd = RunDir(path, shard=shard)
        rd.open({"a": 1}, again)
        rd.append_attempt(make_row(1))
        rd.append(make_row(1))
        rd.close()
    m = json.loads((path / "manifest.json").read_text())
    assert {k: v for k, v in m.items() if k != "resumes"} == m0
    assert [(r["command"], r["versions"], r["shard"]) for r in m["resumes"]] == [
        (again["command"], again["versions"], None),
        (again["command"], again["versions"], "shard1of2")]
    assert all(r["at"] >= m0["created"] for r in m["resumes"])


def two_rows_the_last_torn(tmp_path):
    """A run dir whose second row's write was cut short; returns its episodes.csv."""
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    rd.append(make_row(0))
    rd.append(make_row(1))
    rd.close()
    p = tmp_path / "r" / "episodes.csv"
    p.write_bytes(p.read_bytes()[:-7])
    return p


def test_torn_last_line_is_quarantined(tmp_path, capsys):
    p = two_rows_the_last_torn(tmp_path)
    rd = RunDir(tmp_path / "r")
    done = rd.open({"a": 1}, {})
    rd.close()
    assert set(done) == {"key0"}
    assert "torn line" in capsys.readouterr().err
    assert (tmp_path / "r" / "episodes.csv.torn").read_bytes().startswith(b"key1")
    assert p.read_bytes().endswith(b"\n")


def test_a_start_refused_by_its_rows_leaves_the_torn_line_where_it_is(tmp_path):
    """The rows are refused (here: not this plan's) before anything is repaired: the file, its
    torn tail and the dir's listing are as they were."""
    p = two_rows_the_last_torn(tmp_path)
    before, names = p.read_bytes(), sorted(x.name for x in (tmp_path / "r").iterdir())

    def refuse(done):
        assert set(done) == {"key0"}
        raise BenchError("not this plan")
    with pytest.raises(BenchError, match="not this plan"):
        RunDir(tmp_path / "r").open({"a": 1}, {}, check=refuse)
    assert p.read_bytes() == before
    assert sorted(x.name for x in (tmp_path / "r").iterdir()) == names


def test_someones_dir_gets_no_lock_and_a_killed_first_write_does_not_block(tmp_path):
    d = tmp_path / "notes"
    d.mkdir()
    (d / "notes.txt").write_text("hi")
    with pytest.raises(BenchError, match="not a run dir's"):
        RunDir(d).open({"a": 1}, {})
    assert [x.name for x in d.iterdir()] == ["notes.txt"]
    # a start killed while writing its first manifest leaves its temp file (and locks): ours
    e = tmp_path / "killed"
    e.mkdir()
    (e / ".manifest.json.tmp4242").write_text('{"con')
    (e / ".lock").write_text("4242")
    rd = RunDir(e)
    assert rd.open({"a": 1}, {}) == {}
    rd.close()
    assert (e / "manifest.json").is_file()


def test_a_header_cut_short_is_repaired_not_read_as_another_version(tmp_path):
    """The first start's header write cut short (a full disk): no row is in the file, so the
    next start moves the fragment aside and writes the header, instead of refusing the dir as
    another version's."""
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    rd.close()
    p = tmp_path / "r" / "episodes.csv"
    p.write_text(",".join(COLUMNS)[:17])
    rd = RunDir(tmp_path / "r")
    assert rd.open({"a": 1}, {}) == {}
    rd.append(make_row(0))
    rd.close()
    assert [r["episode_key"] for r in read_rows(p)] == ["key0"]
    assert (tmp_path / "r" / "episodes.csv.torn").read_text().strip() == ",".join(COLUMNS)[:17]


def test_a_seed_of_unicode_digits_is_a_corrupt_row(tmp_path):
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    rd.append({**make_row(0), "seed": "\u00b2"})
    rd.close()
    with pytest.raises(BenchError, match="seed '\u00b2' \\(not an integer\\)"):
        read_rows(tmp_path / "r" / "episodes.csv")


def test_different_config_is_refused_and_nothing_changes(tmp_path):
    rd = RunDir(tmp_path / "r")
    rd.open({"policy": "random", "seeds": [42]}, {})
    rd.append(make_row(0))
    rd.close()
    before = (tmp_path / "r" / "episodes.csv").read_bytes()
    with pytest.raises(SpecMismatch, match="differs in: seeds"):
        RunDir(tmp_path / "r").open({"policy": "random", "seeds": [43]}, {})
    assert (tmp_path / "r" / "episodes.csv").read_bytes() == before


def test_second_writer_is_refused(tmp_path):
    a = RunDir(tmp_path / "r")
    a.open({"a": 1}, {})
    with pytest.raises(BenchError, match="in use by another run"):
        RunDir(tmp_path / "r").open({"a": 1}, {})
    a.close()
    b = RunDir(tmp_path / "r")
    b.open({"a": 1}, {})  # free again once the first closed
    b.close()


def test_foreign_dir_is_refused(tmp_path):
    d = tmp_path / "foreign"
    d.mkdir()
    (d / "episodes.csv").write_text("x,y\n1,2\n")
    with pytest.raises(BenchError, match="not a run dir"):
        RunDir(d).open({"a": 1}, {})
    (d / "manifest.json").write_text("{not json")
    with pytest.raises(BenchError, match="corrupt"):
        RunDir(d).open({"a": 1}, {})


def test_other_environment_is_refused(tmp_path):
    fp = {"mujoco": "3.3.2", "renderer": "egl"}
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {"fingerprint": fp})
    rd.append(make_row(0))
    rd.close()
    with pytest.raises(SpecMismatch, match="another environment.*renderer"):
        RunDir(tmp_path / "r").open({"a": 1}, {"fingerprint": {**fp, "renderer": "osmesa"}})
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {"fingerprint": dict(fp)})
    rd.close()


def test_a_key_known_only_once_a_worker_runs_is_recorded_then_enforced(tmp_path):
    """Ray actors report the GL implementation they render with: the first is written into the
    manifest, another one is refused once rows exist, and the refusal changes nothing."""
    path = tmp_path / "r"
    rd = RunDir(path)
    rd.open({"a": 1}, {"fingerprint": {"mujoco": "3.3.2"}})
    rd.check_fingerprint_key("gl", "Mesa | llvmpipe | 4.5", "worker 0")
    assert json.loads((path / "manifest.json").read_text())["fingerprint"] == {
        "mujoco": "3.3.2", "gl": "Mesa | llvmpipe | 4.5"}
    rd.check_fingerprint_key("gl", "Mesa | llvmpipe | 4.5", "worker 1")  # the same: fine
    rd.append(make_row(0))
    rd.close()
    before = {p.name: p.read_bytes() for p in path.iterdir() if p.is_file()}
    rd = RunDir(path)
    rd.open({"a": 1}, {"fingerprint": {"mujoco": "3.3.2"}})
    with pytest.raises(SpecMismatch, match=r"worker 3 runs in another environment.*gl: run dir "
                                           r"'Mesa \| llvmpipe \| 4.5', worker 'NVIDIA"):
        rd.check_fingerprint_key("gl", "NVIDIA | H100 | 4.6", "worker 3")
    rd.close()
    after = {p.name: p.read_bytes() for p in path.iterdir() if p.is_file()}
    assert after == before
    # no rows yet: the first worker of this process sets it anew (a failed start left it)
    rd = RunDir(tmp_path / "s")
    rd.open({"a": 1}, {})
    rd.check_fingerprint_key("gl", "X", "worker 0")
    rd.close()
    rd = RunDir(tmp_path / "s")
    rd.open({"a": 1}, {})
    rd.check_fingerprint_key("gl", "Y", "worker 0")
    with pytest.raises(SpecMismatch, match="worker 1 runs in another environment"):
        rd.check_fingerprint_key("gl", "X", "worker 1")  # but a second one may not differ
    rd.close()
    assert json.loads((tmp_path / "s" / "manifest.json").read_text())["fingerprint"]["gl"] == "Y"


def test_a_value_spelled_differently_is_another_config(tmp_path):
    """1 and 1.0 hash to different episode keys, so a resume must not take one for the other
    (it would rerun the whole plan into the same dir)."""
    rd = RunDir(tmp_path / "r")
    rd.open({"policy_config": {"scale": 1}}, {})
    rd.append(make_row(0))
    rd.close()
    with pytest.raises(SpecMismatch, match="differs in: policy_config"):
        RunDir(tmp_path / "r").open({"policy_config": {"scale": 1.0}}, {})


def test_a_failed_start_leaves_nothing_that_blocks_the_next(tmp_path, capsys):
    import json

    rd = RunDir(tmp_path / "r")
    rd.open({"policy_config": {"scale": 5}}, {})  # the policy then fails to load
    rd.close()
    rd = RunDir(tmp_path / "r")
    assert rd.open({"policy_config": {"scale": 0.5}}, {}) == {}  # not "a different config"
    assert "holds no episode yet" in capsys.readouterr().err
    assert json.loads((tmp_path / "r" / "manifest.json").read_text())["config"] == {
        "policy_config": {"scale": 0.5}}
    rd.append(make_row(0))
    assert not rd.discard_if_unused()  # a row: kept
    rd.close()
    fresh = RunDir(tmp_path / "new")
    fresh.open({"a": 1}, {})
    assert fresh.discard_if_unused() and not (tmp_path / "new").exists()
    old = RunDir(tmp_path / "r")  # existed before: never removed
    old.open({"policy_config": {"scale": 0.5}}, {})
    assert not old.discard_if_unused() and (tmp_path / "r" / "episodes.csv").is_file()


def test_an_ok_row_is_never_superseded_by_an_error_row():
    from bench.execution.rundir import latest_by_key

    err = {"episode_key": "k", "status": "error"}
    ok = {"episode_key": "k", "status": "ok"}
    err2 = {"episode_key": "k", "status": "error", "attempt": 2}
    assert latest_by_key([err, ok])["k"] is ok and latest_by_key([ok, err])["k"] is ok
    assert latest_by_key([err, err2])["k"] is err2


def test_a_line_break_in_a_cell_stays_on_one_line(tmp_path):
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    rd.append({**make_row(0), "status": "error", "success": "",
               "error": "policy: connection lost\nretry later\r\n"})
    rd.close()
    text = (tmp_path / "r" / "episodes.csv").read_text()
    assert text.count("\n") == 2 and "connection lost retry later" in text
    assert read_rows(tmp_path / "r" / "episodes.csv")[0]["status"] == "error"


def test_other_separators_in_a_cell_are_kept(tmp_path):
    """Only CR and LF are folded: the other characters str.splitlines splits on stay as written."""
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    rd.append({**make_row(0), "instruction": "pick\u2028the\x85bowl\x0cnow\nplease"})
    rd.close()
    assert read_rows(tmp_path / "r" / "episodes.csv")[0]["instruction"] == \
        "pick\u2028the\x85bowl\x0cnow please"


def test_rows_are_utf8_whatever_the_locale(tmp_path):
    """A run under an ASCII locale (no UTF-8 mode) writes and reads back non-ASCII cells: the
    files are UTF-8 by contract, not in the locale's encoding. A lone surrogate (which UTF-8
    cannot hold) is written as its escape, not a crash."""
    import os
    import subprocess
    import sys
    script = tmp_path / "write.py"
    script.write_text(
        "import locale, sys\n"
        "from bench.execution.rundir import RunDir\n"
        "rd = RunDir(sys.argv[1])\n"
        "rd.open({'a': 1}, {})\n"
        "rd.append({'episode_key': 'k', 'policy': 'p', 'suite': 'libero_goal', 'status': 'ok',\n"
        "           'success': 1, 'seed': 7, 'instruction': 'put the cr\\u00e8me br\\u00fbl\\u00e9e'\n"
        "           ' \\u2192 plate', 'error': 'bad \\ud800 surrogate'})\n"
        "rd.close()\n"
        "print(locale.getpreferredencoding(False))\n", encoding="ascii")
    env = {**os.environ, "LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0", "PYTHONCOERCECLOCALE": "0",
           "PYTHONPATH": os.pathsep.join(sys.path)}
    p = subprocess.run([sys.executable, str(script), str(tmp_path / "r")], capture_output=True,
                       text=True, env=env, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().lower() in ("ansi_x3.4-1968", "ascii", "us-ascii")  # it was tested
    row = read_rows(tmp_path / "r" / "episodes.csv")[0]
    assert row["instruction"] == "put the cr\u00e8me br\u00fbl\u00e9e \u2192 plate"
    assert row["error"] == "bad \\ud800 surrogate"


def test_shards_of_another_split_are_refused(tmp_path):
    a = RunDir(tmp_path / "r", shard="shard0of2")
    a.open({"a": 1}, {})
    a.append(make_row(0))
    a.close()
    with pytest.raises(BenchError, match="shards of another split"):
        RunDir(tmp_path / "r", shard="shard0of3").open({"a": 1}, {})
    b = RunDir(tmp_path / "r", shard="shard1of2")
    b.open({"a": 1}, {})
    b.close()


def test_shards_of_two_splits_starting_at_once_do_not_both_run(tmp_path):
    """Shard 0/2 has taken its lock but written nothing yet (open() looks right after locking):
    shard 0/3 must still see it. A lock file nobody holds (a shard that died before writing)
    does not block."""
    a = RunDir(tmp_path / "r", shard="shard0of2")
    a.path.mkdir()
    a.locks.take()  # what open() holds when it looks for other splits
    with pytest.raises(BenchError, match=r"shards of another split \(.lock.shard0of2\)"):
        RunDir(tmp_path / "r", shard="shard0of3").open({"a": 1}, {})
    a.close()
    c = RunDir(tmp_path / "r", shard="shard0of3")
    c.open({"a": 1}, {})
    c.close()


def test_out_that_cannot_be_created_is_one_line(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(BenchError, match="cannot be created"):
        RunDir(tmp_path / "file" / "sub").open({"a": 1}, {})


def test_the_policy_identity_is_kept_and_another_refused(tmp_path):
    from bench.core.provenance import policy_identity
    from policies.base import Policy

    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"weights v1" * 1000)
    pol = Policy(checkpoint=str(ckpt))
    first = policy_identity(pol)
    assert first["files"]["checkpoint"]["size"] == 10000
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    rd.check_policy(first)
    rd.append(make_row(0))
    rd.check_policy(policy_identity(pol))  # the same: fine
    ckpt.write_bytes(b"weights v2" * 1000)  # retrained, same path and size
    with pytest.raises(SpecMismatch, match="another policy.*differs in: files"):
        rd.check_policy(policy_identity(pol))
    rd.close()


def test_a_second_worker_with_another_policy_is_refused_before_any_row(tmp_path):
    """Workers report ready before the first episode ends: the second one's different policy
    must be refused, not written over the first one's policy.json."""
    left = RunDir(tmp_path / "r")  # a start that failed after its manifest and policy.json
    left.open({"a": 1}, {})
    left.close()
    (tmp_path / "r" / "policy.json").write_text('{"name": "left over from a failed start"}')
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    rd.check_policy({"name": "p", "server": {"model": "v1"}})  # a dir with no rows: taken over
    with pytest.raises(SpecMismatch, match="differs in: server"):
        rd.check_policy({"name": "p", "server": {"model": "v2"}})
    rd.close()
    assert json.loads((tmp_path / "r" / "policy.json").read_text())["server"] == {"model": "v1"}


def test_a_shard_never_discards_its_siblings_dir(tmp_path):
    a = RunDir(tmp_path / "r", shard="shard0of2")
    a.open({"a": 1}, {})
    b = RunDir(tmp_path / "r", shard="shard1of2")
    b.open({"a": 1}, {})
    assert not a.discard_if_unused()  # shard 1 may be writing
    b.append(make_row(1))
    a.close()
    b.close()
    assert len(read_rows(tmp_path / "r" / "episodes.shard1of2.csv")) == 1


def test_other_seeds_say_how_to_resume(tmp_path):
    rd = RunDir(tmp_path / "r")
    rd.open({"seeds": [42]}, {})
    rd.append(make_row(0))
    rd.close()
    with pytest.raises(SpecMismatch, match="pass --seed-list 42"):
        RunDir(tmp_path / "r").open({"seeds": [7]}, {})


def test_a_corrupt_policy_json_beside_rows_is_refused(tmp_path):
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    rd.check_policy({"name": "p"})
    rd.append(make_row(0))
    (tmp_path / "r" / "policy.json").write_text("{not json")
    with pytest.raises(BenchError, match="policy.json is corrupt"):
        rd.check_policy({"name": "p"})
    rd.close()


def test_a_large_file_is_fingerprinted_by_its_ends(tmp_path):
    from bench.core.provenance import file_fingerprint

    big = tmp_path / "ckpt.pt"
    data = bytearray(3 << 20)
    big.write_bytes(bytes(data))
    first = file_fingerprint(str(big))
    data[-1] = 1  # the last MiB changes: seen
    big.write_bytes(bytes(data))
    assert file_fingerprint(str(big)) != first and file_fingerprint(str(big))["size"] == 3 << 20


def test_a_shard_start_that_failed_does_not_block_the_corrected_shard(tmp_path, capsys):
    """A shard that failed before any episode (a bad policy arg) left its manifest: a corrected
    shard takes the dir over when no sibling holds it, and is refused while one does."""
    a = RunDir(tmp_path / "r", shard="shard0of2")
    a.open({"policy_config": {"typo": 1}}, {})
    a.close()
    live = RunDir(tmp_path / "r", shard="shard1of2")
    live.open({"policy_config": {"typo": 1}}, {})  # a sibling still running the old options
    with pytest.raises(SpecMismatch, match="differs in: policy_config"):
        RunDir(tmp_path / "r", shard="shard0of2").open({"policy_config": {}}, {})
    live.close()
    b = RunDir(tmp_path / "r", shard="shard0of2")
    assert b.open({"policy_config": {}}, {}) == {}
    assert "holds no episode yet" in capsys.readouterr().err
    b.append(make_row(0))
    c = RunDir(tmp_path / "r", shard="shard1of2")  # the sibling's own lock is still free
    c.open({"policy_config": {}}, {})
    c.close()
    b.close()
    assert json.loads((tmp_path / "r" / "manifest.json").read_text())["config"] == {
        "policy_config": {}}


def test_a_json_file_that_is_not_a_manifest_is_refused_not_replaced(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    for text in ("[]", '{"name": "someone else\'s"}', '{"config": {"lr": 0.1}}'):
        (d / "manifest.json").write_text(text)
        with pytest.raises(BenchError, match="not a manifest written by `bench run`"):
            RunDir(d).open({"a": 1}, {})
        assert (d / "manifest.json").read_text() == text


def test_an_out_that_cannot_be_written_is_one_line(tmp_path):
    """An OSError opening the run dir (here its lock is a folder, as a foreign dir might have)
    or writing a row (a full disk: /dev/full) is one line that says what to do."""
    d = tmp_path / "d"
    (d / ".lock").mkdir(parents=True)
    with pytest.raises(BenchError, match=r"cannot be written \(Is a directory: .*\.lock\)"):
        RunDir(d).open({"a": 1}, {})
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    rd.store._csv.close()
    rd.store._csv = open("/dev/full", "a")
    with pytest.raises(BenchError, match="No space left on device.*rerun the same command"):
        rd.append(make_row(0))
    rd.close()  # its buffer still holds the row that did not fit: no second error
    assert rd.locks.fds == []


def test_a_whole_run_blocked_by_shards_names_them(tmp_path):
    s = RunDir(tmp_path / "r", shard="shard1of2")
    s.open({"a": 1}, {})
    (tmp_path / "r" / ".lock").write_text("999999")  # a stale pid of an earlier whole run
    with pytest.raises(BenchError, match=r"in use by another run \(shards shard1of2\)"):
        RunDir(tmp_path / "r").open({"a": 1}, {})
    s.close()


def test_a_whole_run_repairs_a_dead_shards_torn_line(tmp_path, capsys):
    """A shard killed mid-write leaves a torn line; a whole run over the dir (it holds the dir
    alone) moves it aside with a warning, as for its own file, instead of dropping it unseen."""
    sh = RunDir(tmp_path / "r", shard="shard1of2")
    sh.open({"a": 1}, {})
    sh.append(make_row(0))
    sh.append(make_row(1))
    sh.close()
    p = tmp_path / "r" / "episodes.shard1of2.csv"
    p.write_bytes(p.read_bytes()[:-7])
    capsys.readouterr()
    rd = RunDir(tmp_path / "r")
    assert set(rd.open({"a": 1}, {})) == {"key0"}
    rd.close()
    assert "episodes.shard1of2.csv ended in a torn line" in capsys.readouterr().err
    assert (tmp_path / "r" / "episodes.shard1of2.csv.torn").read_bytes().startswith(b"key1")
    assert p.read_bytes().endswith(b"\n")


def test_a_siblings_instant_alone_check_is_not_in_use(tmp_path):
    """A shard checking that it is alone holds .lock exclusively for an instant; a sibling
    opening at that instant waits it out instead of being refused as "in use"."""
    import fcntl
    import os
    import threading

    a = RunDir(tmp_path / "r", shard="shard0of2")
    a.open({"a": 1}, {})
    fd = a.locks.fds[0]
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as Locks.alone does, held longer
    threading.Timer(0.3, lambda: fcntl.flock(fd, fcntl.LOCK_SH)).start()
    b = RunDir(tmp_path / "r", shard="shard1of2")
    b.open({"a": 1}, {})
    b.close()
    a.close()
    whole = RunDir(tmp_path / "r")  # a whole run's hold is for good: still refused
    whole.open({"a": 1}, {})
    with pytest.raises(BenchError, match="in use by another run"):
        RunDir(tmp_path / "r", shard="shard1of2").open({"a": 1}, {})
    whole.close()
    assert os.path.exists(tmp_path / "r" / "manifest.json")


def test_an_out_holding_someone_elses_files_is_refused_untouched(tmp_path):
    """--out naming an existing dir that is not a run dir (a checkpoint dir, results/ itself):
    refused in one line before anything is written, every file as it was."""
    d = tmp_path / "ckpt"
    d.mkdir()
    (d / "policy.json").write_text('{"mine": true}')
    (d / "model.pt").write_bytes(b"\0" * 10)
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    with pytest.raises(BenchError, match=r"already holds files that are not a run dir's "
                                         r"\(model\.pt, policy\.json\); choose a new or empty dir"):
        RunDir(d).open({"a": 1}, {})
    assert {p.name: p.read_bytes() for p in d.iterdir() if not p.name.startswith(".")} == before
    assert not (d / "manifest.json").exists()
    # an empty dir, or one a start left with only its locks, is taken
    e = tmp_path / "empty"
    (e / ".lock").parent.mkdir()
    (e / ".lock").write_text("")
    RunDir(e).open({"a": 1}, {})


def test_rows_cut_inside_a_character_read_as_a_partial_line(tmp_path):
    """A kill mid-write can cut a row inside a multi-byte character (an instruction or error
    text): the rows before it still read, and the cut line is a partial line, not a file that
    is "not UTF-8"."""
    d = tmp_path / "r"
    rd = RunDir(d)
    rd.open({"a": 1}, {})
    rd.append(make_row(0))
    rd.close()
    tail = format_row({**make_row(1), "error": "caf\u00e9"}).encode()
    with open(d / "episodes.csv", "ab") as f:
        f.write(tail[: tail.index("\u00e9".encode()) + 1])  # the first byte of the two
    notes = []
    assert [r["episode_key"] for r in read_rows(d / "episodes.csv", log=notes.append)] == \
        [make_row(0)["episode_key"]]
    assert len(notes) == 1 and "partial line" in notes[0]


def test_a_policy_json_that_cannot_be_written_is_one_line(tmp_path, monkeypatch):
    """A file system error once workers report ready (here: no hard links) is a BenchError
    naming the dir, not a traceback; no temp file is left behind."""
    d = tmp_path / "r"
    rd = RunDir(d)
    rd.open({"a": 1}, {})

    def no_links(src, dst):
        raise OSError(95, "Operation not supported", str(dst))
    monkeypatch.setattr("os.link", no_links)
    with pytest.raises(BenchError, match=r"cannot be written \(Operation not supported: "):
        rd.check_policy({"name": "p"})
    rd.close()
    assert not list(d.glob(".policy.json.tmp*"))


def test_an_edited_classification_file_is_refused_on_resume(tmp_path):
    """--classification is recorded by path; the levels rows carry come from its content. An
    edit under the same path changes no episode key, so the manifest fingerprints the content
    and a resume after an edit is refused, the rows untouched."""
    import hashlib

    from bench.suites.config import RunConfig
    from bench.execution.runner import input_fingerprint
    from bench.suites.liberoplus import LiberoPlusOptions as Opts
    from tests.helpers import write_official_classification

    cls = tmp_path / "classification.json"
    write_official_classification(cls)
    cfg = RunConfig(policy="noop", suite="libero_plus", options=Opts(classification=str(cls)))
    fp = input_fingerprint(cfg)
    assert fp == {"classification_sha256": hashlib.sha256(cls.read_bytes()).hexdigest()}
    assert input_fingerprint(RunConfig(policy="noop", suite="libero_plus")) == {}
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {"fingerprint": fp})
    rd.append(make_row(0))
    rd.close()
    cls.write_text(cls.read_text().replace('"difficulty_level": 1', '"difficulty_level": 2', 1))
    before = (tmp_path / "r" / "episodes.csv").read_bytes()
    with pytest.raises(SpecMismatch, match="classification_sha256"):
        RunDir(tmp_path / "r").open({"a": 1}, {"fingerprint": input_fingerprint(cfg)})
    assert (tmp_path / "r" / "episodes.csv").read_bytes() == before
    with pytest.raises(BenchError, match="--classification .* cannot be read"):
        input_fingerprint(RunConfig(policy="noop", suite="libero_plus", options=Opts(
            classification=str(tmp_path / "gone.json"))))


def test_a_file_with_other_columns_is_not_appended_to(tmp_path):
    """Rows are appended in this version's column order: under another header they would be
    misread, so the resume is refused and the file kept as it was."""
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    rd.append(make_row(0))
    rd.close()
    path = tmp_path / "r" / "episodes.csv"
    lines = path.read_text().splitlines(keepends=True)
    cols = lines[0].rstrip("\n").split(",")
    swapped = ",".join([cols[1], cols[0], *cols[2:]]) + "\n"
    path.write_text(swapped + "".join(lines[1:]))
    before = path.read_bytes()
    with pytest.raises(BenchError, match="has other columns than this version writes"):
        RunDir(tmp_path / "r").open({"a": 1}, {})
    assert path.read_bytes() == before


def write_old(path, rows, n=28):
    """A rows file as a version that wrote only the first ``n`` columns wrote it."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS[:n])
    for r in rows:
        w.writerow(["" if r.get(c) is None else r.get(c) for c in COLUMNS[:n]])
    path.write_bytes(buf.getvalue().encode())


def test_an_older_versions_files_gain_the_new_header_their_rows_untouched(tmp_path, capsys):
    """A whole run upgrades every rows file of the dir (its shards' and attempts too) under its
    lock; the rows' bytes stay; old rows read with the new fields empty, new rows beside them
    with theirs; and a row with a count of fields no version wrote is still corrupt."""
    from bench.execution.rows import SCHEMAS

    assert SCHEMAS[0] == 28 and SCHEMAS[-1] == len(COLUMNS) and COLUMNS[28] == "end_reason"
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    rd.close()
    d = tmp_path / "r"
    files = {"episodes.csv": [make_row(0)], "attempts.csv": [make_row(9)],
             "episodes.shard0of2.csv": [make_row(1)], "attempts.shard1of2.csv": []}
    for name, rs in files.items():
        write_old(d / name, rs)
    before = {name: (d / name).read_bytes() for name in files}
    rd = RunDir(d)
    done = rd.open({"a": 1}, {})
    assert set(done) == {"key0", "key1"} and done["key0"]["end_reason"] == ""
    rd.append({**make_row(2), "end_reason": "max_steps", "goal_final": 0.5, "goal_best": 1.0,
               "goal_held": "On(a,b);In(c,d_region)"})
    rd.close()
    assert "was written by an older version (28 columns)" in capsys.readouterr().err
    for name in files:
        head, _, body = (d / name).read_bytes().partition(b"\n")
        assert head == ",".join(COLUMNS).encode(), name
        assert body.startswith(before[name].partition(b"\n")[2]), name
    rows = read_rows(d / "episodes.csv")
    assert [r["episode_key"] for r in rows] == ["key0", "key2"]
    assert all(list(r) == COLUMNS for r in rows)
    assert [r["goal_final"] for r in rows] == ["", "0.5"]
    assert rows[1]["goal_held"] == "On(a,b);In(c,d_region)" and rows[0]["goal_held"] == ""
    # 30 fields: no version wrote that many, so it is a corrupt line, not an old row
    with open(d / "episodes.csv", "a") as f:
        f.write(format_row(make_row(3)).rsplit(",", 2)[0] + "\n")
    with pytest.raises(BenchError, match="episodes.csv:4 has the wrong number of fields"):
        read_rows(d / "episodes.csv")


def test_a_shard_upgrades_its_own_files_and_a_refused_start_none(tmp_path):
    """A shard holds only its own files (its siblings may be appending to theirs); a start
    refused (another config) changes nothing, the old header included."""
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    rd.close()
    d = tmp_path / "r"
    (d / "episodes.csv").unlink()
    (d / "attempts.csv").unlink()
    write_old(d / "episodes.shard0of2.csv", [make_row(0)])
    write_old(d / "episodes.shard1of2.csv", [make_row(1)])
    sibling = (d / "episodes.shard1of2.csv").read_bytes()
    with pytest.raises(SpecMismatch):
        RunDir(d, shard="shard0of2").open({"a": 2}, {})
    assert (d / "episodes.shard0of2.csv").read_bytes().startswith(b",".join(
        c.encode() for c in COLUMNS[:28]) + b"\n")
    rd = RunDir(d, shard="shard0of2")
    done = rd.open({"a": 1}, {})
    rd.close()
    assert set(done) == {"key0", "key1"}  # the sibling's old rows are read too
    assert (d / "episodes.shard0of2.csv").read_bytes().partition(b"\n")[0] == \
        ",".join(COLUMNS).encode()
    assert (d / "episodes.shard1of2.csv").read_bytes() == sibling
