"""Rerun recordings (--record rerun): a real tiny episode's recordings/<episode_key>.rrd, read
back with rerun's own reader (rerun.chunk.RrdReader): its entities, one row per step on the
``step`` timeline, the images the policy saw after the perturbation, and the perturbation's
realised parameters as static data. Written as a trace is: a failure flags the row."""

import json

import cv2
import numpy as np
import pytest

from bench.sim import traces
from bench.sim.recording import entities
from tests.helpers import FAST, rows, run_bench

pytestmark = pytest.mark.sim

TINY = ["--suite", "libero_goal", "--tasks", "2", "--episodes-per-task", "1", *FAST]


def static_text(path, entity: str) -> str:
    from rerun.chunk import RrdReader

    for c in RrdReader(str(path)).stream():
        if c.entity_path == entity and c.is_static:
            rb = c.to_record_batch()
            col = next(n for n in rb.schema.names if n.endswith(":text"))
            return rb.column(col).to_pylist()[0][0]
    raise AssertionError(f"no static {entity} in {path}")


def camera_frames(path, cam: str) -> dict[int, np.ndarray]:
    from rerun.chunk import RrdReader

    out = {}
    for c in RrdReader(str(path)).stream():
        if c.entity_path == f"/camera/{cam}" and not c.is_static:
            rb = c.to_record_batch()
            blob = next(n for n in rb.schema.names if n.endswith(":blob"))
            for step, b in zip(rb.column("step").to_pylist(), rb.column(blob).to_pylist()):
                img = cv2.imdecode(np.frombuffer(bytes(b[0]), np.uint8), cv2.IMREAD_COLOR)
                out[step] = img[:, :, ::-1]  # RGB, as the policy saw it
    return out


def jpeg(rgb: np.ndarray) -> np.ndarray:
    """An image as the recording encodes it, decoded."""
    from bench.sim.recording import JPEG_QUALITY

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1]


def test_a_recording_holds_every_step_and_what_the_policy_saw(tmp_path):
    out, dump = tmp_path / "r", tmp_path / "dump"
    dump.mkdir()
    p = run_bench("run", "--policy", "tests.standins.traces:DumpImagesPolicy", *TINY,
                  "--perturb", "noise:kind=gaussian_noise,level=5", "--record", "rerun",
                  "--policy-arg", f"dump_dir={dump}", "--out", str(out))
    assert p.returncode == 0, p.stderr
    (r,) = rows(out)
    key = r["episode_key"]
    assert r["status"] == "ok" and r["flags"] == ""
    assert sorted(f.name for f in (out / "recordings").iterdir()) == [".partial", f"{key}.rrd"]
    assert not list((out / "recordings" / ".partial").iterdir())
    rrd = out / "recordings" / f"{key}.rrd"
    ent = entities(rrd)
    steps = set(range(1, 9))  # 2 wait steps + 6 policy steps
    states = set(range(0, 9))  # the reset, then after each step
    queries = {2, 7}  # after the wait steps, and after the first chunk's 5 rows
    want = {"/action": steps, "/done": steps, "/proprio/eef_pos": states,
            "/proprio/eef_quat": states, "/proprio/gripper_qpos": states,
            "/proprio/joint_pos": states, "/goal/predicates": states, "/goal/fraction": states,
            "/policy/chunk": queries, "/policy/latency_s": queries,
            "/camera/agentview": queries, "/camera/wrist": queries}
    for e, s in want.items():
        assert ent[e]["steps"] == s and ent[e]["rows"] == len(s), (e, ent[e])
    assert ent["/episode"]["static"] and ent["/perturbations"]["static"]
    # the perturbation's realised parameters, as the row's variant holds them
    pert = json.loads(static_text(rrd, "/perturbations"))
    assert pert == json.loads(r["variant"]) and pert["noise"]["kind"] == "gaussian_noise"
    episode = json.loads(static_text(rrd, "/episode"))
    assert episode["episode_key"] == key and episode["steps"] == 6
    assert episode["end_reason"] == r["end_reason"] == "max_steps"
    # the cameras as the policy saw them, noise and all: each frame is the JPEG of the very
    # pixels the policy was given at that query (not those of another query)
    for cam in ("agentview", "wrist"):
        frames = camera_frames(rrd, cam)
        seen = [np.load(dump / f"{key}_{q}.npz")[cam] for q in range(len(queries))]
        for q, step in enumerate(sorted(queries)):
            assert frames[step].shape == seen[q].shape == (64, 64, 3)
            assert np.array_equal(frames[step], jpeg(seen[q])), (cam, step)
        assert not np.array_equal(jpeg(seen[0]), jpeg(seen[1]))
    # the same numbers as the trace, which is written beside it
    t = traces.load(out, key)
    assert ent["/action"]["rows"] == len(t.action) and ent["/policy/chunk"]["rows"] == len(
        t.query_step)


def test_a_recording_of_an_image_free_policy_still_has_its_cameras(tmp_path):
    """noop reads no image; the recording renders them at its queries anyway (the frames a
    policy would have seen), and the row's outcome is the same as without the recording."""
    runs = {}
    for name, extra in (("plain", []), ("rec", ["--record", "rerun"])):
        p = run_bench("run", "--policy", "noop", *TINY, "--out", str(tmp_path / name), *extra)
        assert p.returncode == 0, p.stderr
        runs[name] = rows(tmp_path / name)[0]
    same = ("episode_key", "success", "steps", "end_reason", "goal_final", "goal_best")
    assert {k: runs["plain"][k] for k in same} == {k: runs["rec"][k] for k in same}
    ent = entities(tmp_path / "rec" / "recordings" / f"{runs['rec']['episode_key']}.rrd")
    assert ent["/camera/agentview"]["steps"] == ent["/camera/wrist"]["steps"] == {2, 7}
    assert not (tmp_path / "plain" / "recordings").exists()


def test_a_recording_that_cannot_be_saved_flags_its_row(tmp_path):
    out = tmp_path / "r"
    p = run_bench("run", "--policy", "tests.standins.traces:BlockSideOutputsPolicy",
                  "--suite", "libero_goal", "--tasks", "2", "--episodes-per-task", "2", *FAST,
                  "--record", "rerun", "--policy-arg", f"run_dir={out}", "--out", str(out))
    assert p.returncode == 0, p.stderr
    rs = {r["init_state"]: r for r in rows(out)}
    assert rs["0"]["status"] == "ok" and rs["0"]["flags"] == "trace_lost;recording_lost"
    assert f"warning: recording of {rs['0']['episode_key']} not saved" in p.stderr
    assert rs["1"]["flags"] == ""
    assert (out / "recordings" / f"{rs['1']['episode_key']}.rrd").is_file()
    assert not list((out / "recordings" / ".partial").iterdir())


def test_an_unknown_record_kind_is_one_line(tmp_path):
    p = run_bench("run", "--policy", "noop", *TINY, "--record", "mcap",
                  "--out", str(tmp_path / "r"))
    assert p.returncode == 2 and "invalid choice: 'mcap'" in p.stderr
    assert not (tmp_path / "r").exists()
    from bench import api
    from bench.core.errors import BenchError

    with pytest.raises(BenchError, match="--record must be rerun"):
        api.run("noop", "libero_goal", tasks=[2], episodes_per_task=1, max_steps=2,
                out=str(tmp_path / "r2"), record="mcap")
    assert not (tmp_path / "r2").exists()
