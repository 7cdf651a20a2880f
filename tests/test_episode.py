"""The loop's wait / replan / step-limit behaviour: on a tiny fake env, then on the real one."""

from pathlib import Path

import numpy as np
import pytest

from bench.execution.episode import check_chunk, run_episode
from bench.core.errors import EpisodeError
from bench.core.spec import EpisodeSpec
from policies.base import Policy


def spec(**kw):
    base = dict(suite="libero_spatial", task_suite="libero_spatial", task_id=0, task_name="t",
                bddl_file="x.bddl", init_states_file="x", init_state=0, instruction="do it",
                seed=1, policy="counting", policy_config={}, max_steps=12, wait_steps=3,
                replan_steps=5)
    base.update(kw)
    return EpisodeSpec(**base)


class FakeEnv:
    """Loop-logic double: succeeds at a chosen step; records every action."""

    def __init__(self, success_at=None):
        self.actions, self.success_at = [], success_at

    def reset(self, seed=None, options=None):
        self.actions, self.renders = [], []
        return {"instruction": options["instruction"]}, {"instruction": options["instruction"]}

    def step(self, a, render=False):
        self.actions.append(np.array(a))
        self.renders.append(render)
        done = self.success_at is not None and len(self.actions) >= self.success_at
        return {}, 0.0, done, False, {}

    def images(self):  # the real env's contract: a step before a read must ask for images
        assert not self.renders or self.renders[-1], "images() after a step that did not render"
        return {"agentview": np.zeros((4, 4, 3), np.uint8), "wrist": np.zeros((4, 4, 3), np.uint8)}


class CountingPolicy(Policy):
    name = "counting"

    def __init__(self, chunk=8):
        super().__init__()
        self.calls, self.chunk = 0, chunk

    def act(self, obs):
        assert obs["agentview_image"].ndim == 3 and obs["wrist_image"].dtype == np.uint8
        self.calls += 1
        a = np.zeros((self.chunk, 7))
        a[:, 0] = self.calls * 100 + np.arange(self.chunk)  # identifies call and row
        return a


def test_wait_replan_and_limit():
    env, pol = FakeEnv(), CountingPolicy()
    out = run_episode(env, pol, spec(), init_state=None)
    assert out["success"] == 0 and out["steps"] == 12
    assert len(env.actions) == 3 + 12
    # images are asked for only on the steps a query follows: the last wait step, then every 5th
    assert [i for i, r in enumerate(env.renders) if r] == [2, 3 + 4, 3 + 9]
    assert all((a == [0, 0, 0, 0, 0, 0, -1]).all() for a in env.actions[:3])
    assert pol.calls == 3  # at policy steps 0, 5, 10
    xs = [a[0] for a in env.actions[3:]]
    assert xs == [100, 101, 102, 103, 104, 200, 201, 202, 203, 204, 300, 301]


def test_success_stops_the_episode():
    env = FakeEnv(success_at=3 + 7)
    out = run_episode(env, CountingPolicy(), spec(), init_state=None)
    assert out["success"] == 1 and out["steps"] == 7


def test_short_chunk_is_requeried_and_said():
    """A chunk shorter than replan_steps runs whole and the policy is asked sooner; the outcome
    says so (the row's flags get short_chunk), since the protocol's replan did not hold."""
    env, pol = FakeEnv(), CountingPolicy(chunk=2)
    out = run_episode(env, pol, spec(max_steps=6), init_state=None)
    assert pol.calls == 3 and out["short_chunk"] == 2
    assert run_episode(FakeEnv(), CountingPolicy(chunk=5), spec(), None)["short_chunk"] is None


def test_a_short_chunk_fails_the_episode_where_the_protocol_asserts_its_length():
    """openpi's loop asserts a chunk has replan_steps actions and counts the episode it cannot
    finish as failed: under strict_chunks the episode ends there, a failure said why."""
    env, pol = FakeEnv(), CountingPolicy(chunk=2)
    out = run_episode(env, pol, spec(max_steps=6), None, strict_chunks=True)
    assert pol.calls == 1 and out["success"] == 0 and out["steps"] == 0
    assert out["ended"][0] == "invalid_action" and "2 actions, fewer than replan_steps 5" in \
        out["ended"][1] and len(env.actions) == 3  # the wait steps only
    out = run_episode(FakeEnv(), CountingPolicy(chunk=5), spec(), None, strict_chunks=True)
    assert "ended" not in out and out["steps"] == 12


class UnstableEnv(FakeEnv):
    """The simulator goes unstable at one step (counting wait steps), as env.step reports it."""

    def __init__(self, at):
        super().__init__()
        self.at = at

    def step(self, a, render=False):
        out = super().step(a, render)
        if len(self.actions) == self.at:
            raise EpisodeError("sim_unstable", "MuJoCo warning mjWARN_BADQACC")
        return out


def test_instability_after_a_policy_step_is_a_failure_before_it_an_infra_error():
    """The policy drove the scene unstable: a failed episode, as upstream's loop runs on from
    MuJoCo's reset to a failure. In the wait steps, before the policy acted: the scene's own
    fault, an infra error (retried, never counted)."""
    out = run_episode(UnstableEnv(at=3 + 4), CountingPolicy(), spec(), None)
    assert out["success"] == 0 and out["steps"] == 4
    assert out["ended"] == ("sim_unstable", "MuJoCo warning mjWARN_BADQACC")
    with pytest.raises(EpisodeError) as e:
        run_episode(UnstableEnv(at=2), CountingPolicy(), spec(), None)
    assert e.value.phase == "sim_unstable"


@pytest.mark.parametrize("bad, msg", [(np.zeros((3, 6)), "shape"), (np.full((2, 7), np.nan), "NaN"),
                                      (np.zeros((0, 7)), "shape"),
                                      ({"actions": np.zeros((5, 7))}, "array of numbers, got dict"),
                                      ([[0.0] * 7, [0.0] * 6], "array of numbers, got list")])
def test_bad_chunks_are_refused(bad, msg):
    with pytest.raises(EpisodeError, match=msg) as e:
        check_chunk(bad)
    assert e.value.phase == "policy"


def test_a_nan_chunk_ends_the_episode_as_a_failure():
    class NaNAfterTwo(CountingPolicy):
        def act(self, obs):
            chunk = super().act(obs)
            return np.full_like(chunk, np.nan) if self.calls > 2 else chunk

    pol = NaNAfterTwo(chunk=2)
    out = run_episode(FakeEnv(), pol, spec(max_steps=10), init_state=None)
    assert out["success"] == 0 and out["steps"] == 4 and pol.calls == 3
    assert out["ended"] == ("invalid_action", "action chunk contains NaN or inf")


def test_every_outcome_says_how_it_ended(tmp_path):
    """end_reason for each way an episode ends; an env without a BDDL goal (this double) has
    empty goal columns; the log records every step, query and chunk, short or refused."""
    from bench.sim.traces import EpisodeLog

    class NaNAfterTwo(CountingPolicy):
        def act(self, obs):
            chunk = super().act(obs)
            return np.full_like(chunk, np.nan) if self.calls > 2 else chunk

    cases = [(FakeEnv(success_at=3 + 7), CountingPolicy(), {}, "success"),
             (FakeEnv(), CountingPolicy(), {}, "max_steps"),
             (FakeEnv(), NaNAfterTwo(chunk=2), {}, "invalid_action"),
             (FakeEnv(), CountingPolicy(chunk=2), {"strict_chunks": True}, "invalid_action"),
             (UnstableEnv(at=3 + 4), CountingPolicy(), {}, "sim_unstable")]
    for env, pol, kw, reason in cases:
        out = run_episode(env, pol, spec(), None, **kw)
        assert out["end_reason"] == reason, (reason, out)
        assert (out["goal_final"], out["goal_best"], out["goal_held"]) == ("", "", "")
    s = spec(max_steps=6)
    log = EpisodeLog(s, tmp_path / "traces")
    out = run_episode(FakeEnv(), NaNAfterTwo(chunk=2), s, None, log=log)
    assert out["end_reason"] == "invalid_action" and out["steps"] == 4
    a = log.arrays(out)
    assert a["action"].shape == (3 + 4, 7) and a["goal"].shape == (3 + 4 + 1, 0)
    assert list(a["query_step"]) == [3, 5, 7] and list(a["chunk_offsets"]) == [0, 2, 4, 4]
    assert np.isfinite(a["latency_s"]).all() and (a["latency_s"] >= 0).all()
    assert [x[0] for x in a["action"][3:]] == [100, 101, 200, 201]
    assert np.isnan(a["eef_pos"]).all()  # this double reports no proprio
    assert log.close(out) == {}
    assert (tmp_path / "traces" / f"{s.episode_key}.npz").is_file()


def test_policy_exception_is_tagged():
    class Boom(CountingPolicy):
        def act(self, obs):
            raise RuntimeError("kaput")

    with pytest.raises(EpisodeError, match="policy: RuntimeError: kaput"):
        run_episode(FakeEnv(), Boom(), spec(), init_state=None)


@pytest.mark.sim
def test_real_env_counts_steps_and_renders_only_at_queries(libero_env, spatial_task0):
    from bench.sim.libero import load_init_states

    init = load_init_states(spatial_task0.init_states_file)[0]
    pol = CountingPolicy()
    before = libero_env.frames_rendered
    out = run_episode(libero_env, pol, spec(max_steps=11, wait_steps=2,
                                            bddl_file=spatial_task0.bddl_file), init)
    assert out["steps"] == 11 and pol.calls == 3
    # Two cameras per query, nothing on the other 10 physics steps.
    assert libero_env.frames_rendered - before == 2 * 3


def test_the_recorder_never_raises_and_says_what_it_lost(tmp_path):
    """Real OpenCV writer: a frame of another size is lost, not dropped unseen; a finished video
    replaces an earlier attempt's video of the other outcome; nothing partial is left."""
    from bench.sim.video import Recorder

    s = spec(wait_steps=0)
    frame = {"agentview": np.zeros((32, 32, 3), np.uint8), "wrist": np.zeros((32, 32, 3), np.uint8)}
    r = Recorder(tmp_path / "v", s)
    r.add(frame)
    r.add({"agentview": np.zeros((16, 16, 3), np.uint8)})
    assert "frame 1 is (16, 16, 3), not (32, 64, 3)" in r.close(True)
    assert list((tmp_path / "v").rglob("*.mp4")) == []
    stale = tmp_path / "v" / f"{r.stem}_failure.mp4"
    stale.write_bytes(b"an earlier attempt's video")
    r = Recorder(tmp_path / "v", s)
    for _ in range(3):
        r.add(frame)
    assert r.close(True) is None
    assert [p.name for p in (tmp_path / "v").rglob("*.mp4")] == [f"{r.stem}_success.mp4"]
    (tmp_path / "f").write_text("")
    r = Recorder(tmp_path / "f" / "v", s)  # a folder under a file: lost from the start
    r.add(frame)
    assert r.close(False).startswith("cannot create")
    r = Recorder(tmp_path / "v", s)  # frames the file does not hold (the encoder dropped them)
    r.add(frame)
    r.frames += 2
    assert r.close(False) == f"{r.stem}.mp4 holds 1 of its 3 frames (disk full?)"
    # lost or saved, an earlier attempt's video of the other outcome does not stay
    assert list((tmp_path / "v").rglob("*.mp4")) == []


def test_sweeps_remove_only_unfinished_recordings_nobody_is_writing(tmp_path):
    """The end of a run removes its own episodes' partial recordings, not a sibling shard's nor a
    finished video, nor the folder a sibling records in; a Ray actor removes the folders of
    dead actors on its node (their lock free), not of live ones (their lock held)."""
    import subprocess
    import sys

    from bench.sim.video import NodeFolder, stem, sweep_partials, video_name

    mine, other = spec(init_state=0), spec(init_state=1)
    part = tmp_path / "v" / ".partial"
    part.mkdir(parents=True)
    for name in (f"{stem(mine)}.mp4", video_name(mine, True), f"{stem(other)}.mp4"):
        (part / name).write_bytes(b"x")
    (tmp_path / "v" / video_name(mine, False)).write_bytes(b"done")
    sweep_partials(tmp_path / "v", [mine])
    assert [p.name for p in part.iterdir()] == [f"{stem(other)}.mp4"]
    assert (tmp_path / "v" / video_name(mine, False)).exists()
    sweep_partials(tmp_path / "v", [other])
    assert part.is_dir() and not list(part.iterdir())

    node = tmp_path / "node"
    node.mkdir()
    # another process's actor folder, alive (it holds its lock) until told to exit
    live = subprocess.Popen(
        [sys.executable, "-c", "import sys, pathlib; from bench.sim.video import NodeFolder; "
         f"f = NodeFolder({str(node)!r}, 0); pathlib.Path(f.path, '.partial').mkdir(parents=True); "
         "print(f.path, flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=Path(__file__).parents[1])
    live_path = live.stdout.readline().strip()
    dead = subprocess.run(
        [sys.executable, "-c", "import pathlib; from bench.sim.video import NodeFolder; "
         f"f = NodeFolder({str(node)!r}, 1); pathlib.Path(f.path, '.partial', 'a.mp4').parent.mkdir(parents=True); "
         "pathlib.Path(f.path, '.partial', 'a.mp4').write_bytes(b'x'); print(f.path)"],
        capture_output=True, text=True, check=True, cwd=Path(__file__).parents[1]).stdout.strip()
    (node / "other-1-2").mkdir()
    me = NodeFolder(str(node), 2)
    assert Path(dead).is_dir() and Path(dead + ".lock").exists()
    me.sweep()
    assert not Path(dead).exists() and not Path(dead + ".lock").exists()
    assert Path(live_path, ".partial").is_dir() and (node / "other-1-2").is_dir()
    live.communicate("")  # it exits: its lock is free, and the next sweep removes its folder
    me.sweep()
    assert sorted(p.name for p in node.iterdir()) == sorted(["other-1-2",
                                                             Path(me.path).name + ".lock"])
    me.remove()
    assert [p.name for p in node.iterdir()] == ["other-1-2"]


class CountingRecorder:
    def __init__(self):
        self.frames = 0

    def add(self, images):
        self.frames += 1


@pytest.mark.parametrize("wait", [0, 3])
def test_the_video_has_a_frame_per_step_and_the_first_the_policy_saw(wait):
    """One frame after every step (the wait steps' too); with no wait steps the reset frame,
    which is the first image the policy reads, comes first."""
    rec = CountingRecorder()
    out = run_episode(FakeEnv(), CountingPolicy(), spec(wait_steps=wait, max_steps=7),
                      init_state=None, recorder=rec)
    assert out["steps"] == 7 and rec.frames == 7 + (wait if wait else 1)


@pytest.mark.sim
def test_a_batch_of_more_episodes_than_the_scene_cache_keeps_every_env_alive():
    """Worker.iter_batch steps K envs of one scene in lockstep: each must stay built until its
    episode ends, whoever calls it (the scene LRU holds one scene per slot)."""
    import dataclasses

    from bench.suites.config import RunConfig
    from bench.suites import plan
    from bench.execution.worker import MAX_SCENES, Worker

    specs = plan(RunConfig(policy="random", suite="libero_goal", tasks=(2,),
                           episodes_per_task=MAX_SCENES + 1, max_steps=4, image_size=64))
    specs = [dataclasses.replace(s, wait_steps=1) for s in specs]
    w = Worker("random", {}, "openpi")
    rows = list(w.iter_batch([(s, 1) for s in specs]))
    assert [(r["status"], r["error"], r["steps"]) for r in rows] == [("ok", "", 4)] * len(specs)
