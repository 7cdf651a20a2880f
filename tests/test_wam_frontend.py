"""The shared WAM front end against values worked out by hand from upstream's eval code."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.core.errors import BenchError, DependencyNotInstalled  # noqa: E402
from policies import make_policy  # noqa: E402
from policies import wam  # noqa: E402
from policies.base import EpisodeInfo  # noqa: E402

FACTORY = "tests.standins.wam_standin:make"
DREAM_STATS = {"state": {"min": [-1.0] * 8, "max": [1.0] * 8},
               "action": {"min": [-1.0] * 6 + [0.0], "max": [1.0] * 7}}


def fastwam_stats(state_lo, state_hi, act_lo, act_hi) -> dict:
    def sec(lo, hi):
        return {"default": {"global_min": lo, "global_max": hi, "global_mean": [0.0] * len(lo),
                            "stepwise_min": [lo], "stepwise_max": [hi]}}

    return {"state": sec(state_lo, state_hi), "action": sec(act_lo, act_hi), "num_episodes": 3}


# --- images -------------------------------------------------------------------------------------
def test_crop_resize_wide_image_downsamples_with_antialias_then_crops():
    # 4x8 image, column j holds 10j+5. Size 2: scale = max(2/8, 2/4) = 0.5 -> resized to 4x2.
    # PIL bilinear at scale 0.5 has support 2: output column 1 centres at input x=3 and weighs
    # columns 1..4 by 1/8, 3/8, 3/8, 1/8 -> (15 + 3*25 + 3*35 + 45)/8 = 30; column 2 -> 50.
    # The centre crop keeps columns (4-2)//2 = 1 and 2 of the resized width 4.
    img = np.zeros((4, 8, 3), np.uint8)
    img[:] = (10 * np.arange(8) + 5)[None, :, None]
    out = wam.center_crop_resize(img, 2)
    assert out.shape == (2, 2, 3) and out.dtype == np.uint8
    assert (out[..., 0] == [[30, 50], [30, 50]]).all()
    tall = wam.center_crop_resize(np.ascontiguousarray(img.transpose(1, 0, 2)), 2)
    assert (tall[..., 0] == [[30, 30], [50, 50]]).all()


def test_crop_resize_upsamples_bilinear_and_rounds_the_size():
    # 1x2 image [0, 200] to size 2: scale = max(2/2, 2/1) = 2 -> 4 wide, 2 high. Output column 1
    # centres at input x=0.75: 0.75*0 + 0.25*200 = 50; column 2: 150. Crop keeps columns 1, 2.
    img = np.zeros((1, 2, 3), np.uint8)
    img[0, 1] = 200
    assert (wam.center_crop_resize(img, 2)[..., 1] == [[50, 150], [50, 150]]).all()
    # 3x5 to 2: scale = max(2/5, 2/3) = 2/3 -> (round(3.33), round(2)) = 3x2, crop left 0.
    assert wam.center_crop_resize(np.zeros((3, 5, 3), np.uint8), 2).shape == (2, 2, 3)


def test_crop_resize_rejects_non_uint8():
    with pytest.raises(ValueError, match="uint8"):
        wam.center_crop_resize(np.zeros((4, 4, 3), np.float32), 2)


def test_model_image_concatenates_agentview_then_wrist_without_rotating():
    a = np.zeros((8, 8, 3), np.uint8)
    a[0, 0] = 255  # top-left marker
    w = np.full((8, 8, 3), 7, np.uint8)
    out = wam.model_image(a, w, 8)
    assert out.shape == (8, 16, 3)
    assert out[0, 0, 0] == 255 and (out[:, 8:] == 7).all()
    flipped = wam.model_image(a, w, 8, rotate=True)
    assert flipped[7, 7, 0] == 255 and flipped[0, 0, 0] == 0


def test_image_tensor_scales_after_the_cast_like_upstream():
    import torch as torch
    x = np.array([[[0] * 3, [64] * 3, [128] * 3, [255] * 3]], np.uint8)  # 1x4
    f32 = wam.image_tensor(x, dtype=torch.float32)
    assert tuple(f32.shape) == (1, 3, 1, 4)
    np.testing.assert_allclose(f32[0, 0, 0].numpy(), [-1, 64 * 2 / 255 - 1, 1 / 255, 1], atol=1e-6)
    # bf16: 128*(2/255) = 1.0039 rounds to 1 + 2^-7 (spacing 2^-7 in [1, 2)), minus 1 = 0.0078125;
    # 64*(2/255) = 0.50196 rounds to 0.5 + 2^-8 = 0.50390625, minus 1 = -0.49609375.
    bf = wam.image_tensor(x, dtype=torch.bfloat16)
    assert bf.dtype == torch.bfloat16
    assert bf[0, 0, 0].float().tolist() == [-1.0, -0.49609375, 0.0078125, 1.0]


# --- proprio, stats -----------------------------------------------------------------------------
def test_quat2axisangle_known_quaternions_and_no_mutation():
    s = math.sqrt(0.5)
    q = np.array([0.0, 0.0, s, s])  # 90 degrees about z, xyzw
    np.testing.assert_allclose(wam.quat2axisangle(q), [0, 0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(wam.quat2axisangle([1.0, 0, 0, 0]), [math.pi, 0, 0], atol=1e-12)
    assert (wam.quat2axisangle([0, 0, 0, 1.0]) == 0).all()
    q2 = np.array([0.0, 0, 0, 1.0000001])  # w is clipped to 1 -> zero rotation
    assert (wam.quat2axisangle(q2) == 0).all() and q2[3] == 1.0000001
    np.testing.assert_allclose(wam.axisangle2quat([0, 0, math.pi / 2]), q, atol=1e-12)


def test_proprio_state_is_pos_axisangle_gripper_float32():
    s = math.sqrt(0.5)
    obs = {"eef_pos": np.array([0.1, -0.2, 1.0]), "eef_quat": np.array([0, 0, s, s]),
           "gripper_qpos": np.array([0.04, -0.04])}
    st = wam.proprio_state(obs)
    assert st.dtype == np.float32 and st.shape == (8,)
    np.testing.assert_allclose(st, [0.1, -0.2, 1.0, 0, 0, math.pi / 2, 0.04, -0.04], atol=1e-6)


def test_minmax_normalise_clamp_and_tiny_range_rule():
    # dim0 [0, 2]: scale 1, offset -1; dim1 [-1, 1]: scale 1, offset 0;
    # dim2 [2, 2.00001]: range < 1e-4 -> range 2, scale 1, offset -min = -2 (a shift only).
    n = wam.MinMax([0.0, -1.0, 2.0], [2.0, 1.0, 2.00001])
    np.testing.assert_allclose(n.normalize([1.0, -0.5, 2.5]), [0.0, -0.5, 0.5], atol=1e-6)
    np.testing.assert_allclose(n.normalize([20.0, -9.0, 2.0]), [5.0, -5.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(n.denormalize([0.0, -0.5, 0.5]), [1.0, -0.5, 2.5], atol=1e-6)
    np.testing.assert_allclose(n.denormalize([9.0, 0, 0]), [10.0, 0, 2.0], atol=1e-6)  # no clamp
    g = wam.MinMax([0.0], [1.0])  # gripper: [-1, 1] -> [0, 1]
    np.testing.assert_allclose(g.denormalize([-1.0, 0.0, 1.0]), [0.0, 0.5, 1.0])


def test_load_stats_both_formats(tmp_path):
    fw = tmp_path / "dataset_stats.json"
    fw.write_text(json.dumps(fastwam_stats([0.0] * 8, [2.0] * 8, [-1.0] * 7, [1.0] * 7)))
    st, ac, fmt = wam.load_stats(str(fw))
    assert fmt == "fastwam"
    np.testing.assert_allclose(st.normalize([1.0] * 8), 0.0, atol=1e-6)
    dw = tmp_path / "libero_stats.json"
    dw.write_text(json.dumps(DREAM_STATS))
    st, ac, fmt = wam.load_stats(str(dw))
    assert fmt == "dreamwam"
    np.testing.assert_allclose(ac.denormalize([[0.0] * 7])[0, -1], 0.5)


@pytest.mark.parametrize("payload, match", [
    ({"state": {"mean": [0] * 8}, "action": {"std": [1] * 7}}, "Unknown stats format"),
    ({"foo": 1}, "Unknown stats format"),
    ([1, 2], "Unknown stats format"),
    ({"state": {"min": [0] * 7, "max": [1] * 7}, "action": DREAM_STATS["action"]}, "width 8"),
])
def test_load_stats_errors_are_one_line(tmp_path, payload, match):
    p = tmp_path / "s.json"
    p.write_text(json.dumps(payload))
    with pytest.raises(BenchError, match=match) as e:
        wam.load_stats(str(p))
    assert "\n" not in str(e.value)
    with pytest.raises(BenchError, match="--stats"):
        wam.load_stats(str(tmp_path / "missing.json"))


# --- outputs, prompt, seeds ---------------------------------------------------------------------
def test_gripper_conversion_and_binarisation():
    chunk = np.zeros((4, 7), np.float32)
    chunk[:, 6] = [1.0, 0.0, 0.3, 0.5]  # model: 1 = open
    out = wam.gripper_to_env(chunk, binarize=True)
    assert out[:, 6].tolist() == [-1.0, 1.0, 1.0, 0.0]  # -(2g - 1) -> sign; sign(0) = 0
    np.testing.assert_allclose(wam.gripper_to_env(chunk, binarize=False)[:, 6], [-1, 1, 0.4, 0],
                               atol=1e-6)
    assert chunk[0, 6] == 1.0  # input untouched


def test_prompt_template():
    assert wam.prompt_for("pick up the bowl") == (
        "A video recorded from a robot's point of view executing the following instruction: "
        "pick up the bowl")


def test_noise_seed_modes():
    ep = EpisodeInfo("k", "libero_spatial", 0, "x", 42, 3)
    fixed = wam.NoiseSeeds("fixed_per_call")
    fixed.reset(ep)
    assert [fixed.next() for _ in range(3)] == [42, 42, 42]
    # upstream passes its run seed to every call: the second run seed samples with 43
    fixed.reset(EpisodeInfo("k43", "libero_spatial", 0, "x", 43, 3))
    assert [fixed.next("k43"), fixed.next("k"), fixed.next()] == [43, 42, 43]
    pinned = wam.NoiseSeeds("fixed_per_call", 7)  # --policy-arg seed=7: one value for every run
    pinned.reset(EpisodeInfo("k43", "libero_spatial", 0, "x", 43, 3))
    assert pinned.next() == 7
    per = wam.NoiseSeeds("per_episode", 42)
    per.reset(ep)
    a = [per.next() for _ in range(3)]
    per.reset(ep)
    assert [per.next() for _ in range(3)] == a and len(set(a)) == 3
    per.reset(EpisodeInfo("k2", "libero_spatial", 0, "x", 42, 4))
    assert [per.next() for _ in range(3)] != a
    # two LIBERO-Plus variants of one base task: same task, init state 0 and seed, other keys
    per.reset(EpisodeInfo("variant1", "libero_spatial", 0, "x", 42, 0))
    v1 = [per.next() for _ in range(3)]
    per.reset(EpisodeInfo("variant2", "libero_spatial", 0, "x", 42, 0))
    assert [per.next() for _ in range(3)] != v1
    # two episodes in lockstep on one policy: each keeps its own stream
    per.reset(ep)
    per.reset(EpisodeInfo("k2", "libero_spatial", 0, "x", 42, 4))
    assert [per.next("k") for _ in range(3)] == a


def test_interleaved_episodes_keep_their_own_noise():
    """A policy actor shared by env actors sees resets and calls of many episodes interleaved:
    each episode's calls draw from its own stream, as if it ran alone, and a call for an episode
    with no stream is an error, never another episode's noise."""
    eps = [EpisodeInfo(f"k{i}", "libero_spatial", i, "x", 42, 0) for i in range(100)]
    alone = {}
    for ep in eps:
        s = wam.NoiseSeeds("per_episode")
        s.reset(ep)
        alone[ep.episode_key] = [s.next(ep.episode_key) for _ in range(3)]
    shared = wam.NoiseSeeds("per_episode")
    for ep in eps:  # 100 episodes at once: more than the old 64-stream limit
        shared.reset(ep)
    got = {ep.episode_key: [] for ep in eps}
    for _ in range(3):
        for ep in reversed(eps):
            got[ep.episode_key].append(shared.next(ep.episode_key))
    assert got == alone
    with pytest.raises(RuntimeError, match="no noise stream for episode nope"):
        shared.next("nope")
    assert wam.WamPolicy.shareable and not __import__("policies").policy_class("random").shareable


# --- adapters without the simulator -------------------------------------------------------------
def _obs(value=128, size=32):
    s = math.sqrt(0.5)
    return {"agentview_image": np.full((size, size, 3), value, np.uint8),
            "wrist_image": np.full((size, size, 3), value, np.uint8),
            "eef_pos": np.array([0.0, 0.0, 1.0]), "eef_quat": np.array([0, 0, s, s]),
            "gripper_qpos": np.array([0.02, -0.02]), "joint_pos": np.zeros(7),
            "instruction": "open the drawer"}


@pytest.mark.parametrize("name", ["fastwam", "fastwam_joint", "dreamwam", "dreamwam_uncond"])
def test_adapter_act_with_standin(tmp_path, name):
    import torch  # noqa: F401
    stats = tmp_path / "stats.json"
    stats.write_text(json.dumps(DREAM_STATS))
    pol = make_policy(name, {"model_factory": FACTORY, "stats": str(stats), "device": "cpu",
                             "seed_mode": "fixed_per_call"})
    assert pol.protocol == "fastwam"
    pol.reset(EpisodeInfo("k", "libero_spatial", 0, "open the drawer", 42, 0))
    chunk = pol.act(_obs())
    assert chunk.shape == (32, 7) and pol.last_chunk is chunk  # the loop executes 10 of it
    assert set(np.unique(chunk[:, 6])) <= {-1.0, 0.0, 1.0}
    call = pol.model.calls[-1]
    assert call["seed"] == 42 and call["image_shape"] == [1, 3, 224, 448]
    assert call["image_dtype"] == "torch.float32" and call["num_inference_steps"] == 10
    assert call["prompt"] == wam.prompt_for("open the drawer")
    assert ("num_video_frames" in call) == (name in ("fastwam_joint", "dreamwam"))
    assert pol.metadata()["stats_format"] == "dreamwam"
    # De-normalisation by hand with these stats: arm dims [-1, 1] -> unchanged; gripper [0, 1]:
    # g = (x + 1)/2, env = -(2g - 1) = -x, then sign.
    x = np.zeros((32, 7), np.float32)
    x[:, :6] = 0.25
    x[:16, 6], x[16:, 6] = 0.4, -0.2
    out = pol.postprocess(x)
    # the whole chunk: the episode loop executes the run's replan steps of it
    assert out.shape == (32, 7) and (out[:, :6] == 0.25).all() and (out[:16, 6] == -1).all()
    assert (out[16:, 6] == 1).all()
    with pytest.raises(ValueError, match="shape"):
        pol.postprocess(np.zeros((5, 7)))
    # a diverged model's NaN reaches the loop (which ends the episode as the policy's failure)
    x[3, 2] = np.nan
    assert np.isnan(pol.postprocess(x)[3, 2])


def test_denormalisation_with_fastwam_stats(tmp_path):
    import torch  # noqa: F401
    stats = tmp_path / "dataset_stats.json"
    # action dim0 in [0, 4]: scale 0.5, offset -1 -> y = 0 gives 2, y = 1 gives 4.
    stats.write_text(json.dumps(fastwam_stats([-1.0] * 8, [1.0] * 8, [0.0] * 6 + [0.0],
                                              [4.0] * 6 + [1.0])))
    pol = make_policy("fastwam", {"model_factory": FACTORY, "stats": str(stats), "device": "cpu",
                                  "binarize_gripper": False})
    y = np.zeros((32, 7), np.float32)
    y[:, 0], y[:, 6] = 1.0, 0.5
    out = pol.postprocess(y)
    np.testing.assert_allclose(out[0], [4, 2, 2, 2, 2, 2, -0.5], atol=1e-6)


def test_adapter_errors_name_the_fix(tmp_path):
    import torch  # noqa: F401
    stats = tmp_path / "stats.json"
    stats.write_text(json.dumps(DREAM_STATS))
    with pytest.raises(DependencyNotInstalled, match=r"yuantianyuan01/FastWAM.*pip install -e \."):
        make_policy("fastwam", {})
    with pytest.raises(DependencyNotInstalled, match=r"hustvl/DreamWAM.*dreamwam_joint\.pt"):
        make_policy("dreamwam", {})
    import torch

    if not torch.cuda.is_available():  # default device cuda without a GPU
        with pytest.raises(BenchError, match="--device cpu"):
            make_policy("fastwam", {"model_factory": FACTORY, "stats": str(stats)})
    with pytest.raises(BenchError, match="--stats"):
        make_policy("dreamwam_uncond", {"model_factory": FACTORY, "device": "cpu"})
    with pytest.raises(BenchError, match="unknown policy arg.*horizn"):
        make_policy("fastwam", {"horizn": 3})
    with pytest.raises(BenchError, match="seed_mode"):
        make_policy("fastwam", {"seed_mode": "sometimes"})
    with pytest.raises(BenchError, match="replan_steps"):
        make_policy("fastwam", {"horizon": 8, "replan_steps": 10})


def test_protocol_overrides_and_defaults():
    from policies.fastwam import FastWAMPolicy

    assert FastWAMPolicy.protocol_overrides({"wait_steps": 5, "seed": 1}) == {"wait_steps": 5}
    cfg = wam.WamConfig()
    assert (cfg.horizon, cfg.replan_steps, cfg.num_inference_steps, cfg.wait_steps, cfg.seed,
            cfg.num_video_frames, cfg.binarize_gripper) == (32, 10, 10, 30, None, 9, True)
