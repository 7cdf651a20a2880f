"""Run dir: CSV writing, torn-line repair, manifest checks and the lock."""

import pytest

from bench.errors import BenchError, SpecMismatch
from bench.results import COLUMNS, RunDir, read_rows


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


def test_torn_last_line_is_quarantined(tmp_path, capsys):
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    rd.append(make_row(0))
    rd.append(make_row(1))
    rd.close()
    p = tmp_path / "r" / "episodes.csv"
    data = p.read_bytes()
    p.write_bytes(data[:-7])  # a write cut short
    rd = RunDir(tmp_path / "r")
    done = rd.open({"a": 1}, {})
    rd.close()
    assert set(done) == {"key0"}
    assert "torn line" in capsys.readouterr().err
    assert (tmp_path / "r" / "episodes.csv.torn").read_bytes().startswith(b"key1")
    assert p.read_bytes().endswith(b"\n")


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
    rd.close()
    with pytest.raises(SpecMismatch, match="another environment.*renderer"):
        RunDir(tmp_path / "r").open({"a": 1}, {"fingerprint": {**fp, "renderer": "osmesa"}})
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {"fingerprint": dict(fp)})
    rd.close()
