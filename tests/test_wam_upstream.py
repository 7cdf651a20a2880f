"""The adapters' upstream loading path, against stand-ins of the dreamwam and fastwam packages."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from bench.core.errors import BenchError, DependencyNotInstalled
from policies import make_policy
from policies.base import EpisodeInfo

UPSTREAM = Path(__file__).resolve().parent / "standins" / "upstream"
STATS = {"state": {"min": [-1.0] * 8, "max": [1.0] * 8},
         "action": {"min": [-1.0] * 6 + [0.0], "max": [1.0] * 7}}


@pytest.fixture
def upstream(monkeypatch):
    import torch  # noqa: F401
    monkeypatch.syspath_prepend(str(UPSTREAM))
    monkeypatch.syspath_prepend(str(UPSTREAM / "src"))  # fastwam sits under src/, as upstream's
    yield
    for name in [m for m in sys.modules if m.split(".")[0] in ("dreamwam", "fastwam")]:
        del sys.modules[name]


def _obs():
    s = math.sqrt(0.5)
    return {"agentview_image": np.full((64, 64, 3), 200, np.uint8),
            "wrist_image": np.zeros((64, 64, 3), np.uint8), "eef_pos": np.zeros(3),
            "eef_quat": np.array([0, 0, s, s]), "gripper_qpos": np.zeros(2),
            "joint_pos": np.zeros(7), "instruction": "stack the blocks"}


@pytest.mark.parametrize("name, latent_frames", [("dreamwam", 3), ("dreamwam_uncond", 3)])
def test_dreamwam_upstream_path(upstream, tmp_path, name, latent_frames):
    ckpt, stats = tmp_path / "ck.pt", tmp_path / "libero_stats.json"
    ckpt.write_bytes(b"")
    stats.write_text(json.dumps(STATS))
    pol = make_policy(name, {"checkpoint": str(ckpt), "stats": str(stats), "device": "cpu"})
    import dreamwam

    build = [c for c in dreamwam.CALLS if c.get("event") == "build"][-1]
    assert build["name"] == ("dreamwam_uncond" if name.endswith("uncond") else "dreamwam_joint")
    assert {"event": "load", "path": str(ckpt), "strict": True} in dreamwam.CALLS
    pol.reset(EpisodeInfo("k", "libero_spatial", 0, "stack the blocks", 42, 0))
    assert pol.act(_obs()).shape == (32, 7)  # the whole chunk; the loop executes 10
    call = dreamwam.CALLS[-1]
    # upstream hands (9 - 1)//4 + 1 = 3 latent frames to both settings; uncond ignores them
    assert call["num_video_latent_frames"] == latent_frames and call["num_steps"] == 10
    assert call["seed"] == 42 and call["action_horizon"] == 32 and call["rand_device"] == "cpu"
    assert call["proprio_dtype"] == "torch.float32" and call["proprio_shape"] == [1, 8]
    text = [c for c in dreamwam.CALLS if c.get("event") == "text"][-1]
    assert text["prompts"][0].endswith("instruction: stack the blocks")


def test_dreamwam_missing_checkpoint_names_the_weights(upstream, tmp_path):
    with pytest.raises(BenchError, match=r"dreamwam_uncond\.pt.*hustvl/DreamWAM"):
        make_policy("dreamwam_uncond", {"device": "cpu"})
    ckpt = tmp_path / "ck.pt"
    ckpt.write_bytes(b"")
    bad = tmp_path / "bad.json"
    bad.write_text('{"state": {"mean": 1}, "action": {}}')
    with pytest.raises(BenchError, match="Unknown stats format"):
        make_policy("dreamwam", {"checkpoint": str(ckpt), "stats": str(bad), "device": "cpu"})


def test_fastwam_checks_in_order(upstream, tmp_path):
    with pytest.raises(BenchError, match=r"libero_uncond_2cam224\.pt.*yuanty/fastwam"):
        make_policy("fastwam", {"device": "cpu"})
    with pytest.raises(BenchError, match="needs --checkpoint"):
        make_policy("fastwam_joint", {"device": "cpu"})
    ckpt = tmp_path / "run" / "libero_uncond_2cam224.pt"
    ckpt.parent.mkdir()
    ckpt.write_bytes(b"")
    with pytest.raises(BenchError, match="dataset_stats.json"):
        make_policy("fastwam", {"checkpoint": str(ckpt), "device": "cpu"})
    # the hub's stats name beside the checkpoint is found without --stats
    (tmp_path / "run" / "libero_uncond_2cam224_dataset_stats.json").write_text(json.dumps(
        {"state": {"default": {"global_min": [0.0] * 8, "global_max": [1.0] * 8}},
         "action": {"default": {"global_min": [0.0] * 7, "global_max": [1.0] * 7}}}))
    pol = make_policy("fastwam", {"checkpoint": str(ckpt), "device": "cpu"})
    assert pol.stats_path.endswith("libero_uncond_2cam224_dataset_stats.json")


def _fastwam(tmp_path, name="fastwam", **args):
    ckpt, stats = tmp_path / "ck.pt", tmp_path / "stats.json"
    ckpt.write_bytes(b"")
    stats.write_text(json.dumps(STATS))
    return make_policy(name, {"checkpoint": str(ckpt), "stats": str(stats), "device": "cpu",
                              **args})


@pytest.mark.parametrize("name", ["fastwam", "fastwam_joint"])
def test_fastwam_upstream_path(upstream, tmp_path, name):
    """The hydra config is composed (real hydra, stand-in config tree), the model instantiated
    from it with upstream's eval overrides, the checkpoint loaded and the call made with the
    config's values."""
    pol = _fastwam(tmp_path, name)
    import fastwam

    build = [c for c in fastwam.CALLS if c.get("event") == "build"][-1]
    assert build["joint"] is (name == "fastwam_joint")
    assert build["load_text_encoder"] is True and build["skip_dit_load_from_pretrain"] is True
    assert build["action_dit_pretrained_path"] is None and build["proprio_dim"] == 8
    assert build["model_dtype"] == "torch.float32" and build["device"] == "cpu"
    assert {"event": "load", "path": str(tmp_path / "ck.pt")} in fastwam.CALLS
    pol.reset(EpisodeInfo("k", "libero_spatial", 0, "stack the blocks", 43, 0))
    assert pol.act(_obs()).shape == (32, 7)
    call = fastwam.CALLS[-1]
    assert call["action_horizon"] == 32 and call["num_inference_steps"] == 10
    assert call["seed"] == 43 and call["rand_device"] == "cpu" and call["proprio"] == [1, 8]
    assert call["sigma_shift"] is None and call["text_cfg_scale"] == 1.0
    assert call["negative_prompt"] == "" and call["tiled"] is False
    assert call.get("num_video_frames") == (9 if name == "fastwam_joint" else None)


def test_fastwam_follows_or_refuses_the_task_config(upstream, tmp_path):
    """A task trained on 17-frame clips means a 16-step chunk and 5 video frames upstream: the
    run is refused in one line until the knobs are given, and then runs with them."""
    with pytest.raises(BenchError) as e:
        _fastwam(tmp_path, "fastwam_joint", upstream_config="user_horizon16")
    msg = str(e.value)
    assert "\n" not in msg and "data.train.num_frames-1=16" in msg
    assert "--policy-arg horizon=16,num_video_frames=5 to follow it" in msg
    assert "--policy-arg horizon=32,num_video_frames=9 to keep" in msg
    import fastwam

    assert not [c for c in fastwam.CALLS if c.get("event") == "build"]  # refused before building
    pol = _fastwam(tmp_path, "fastwam_joint", upstream_config="user_horizon16", horizon=16,
                   num_video_frames=5)
    pol.reset(EpisodeInfo("k", "libero_spatial", 0, "stack the blocks", 42, 0))
    assert pol.act(_obs()).shape == (16, 7)
    assert fastwam.CALLS[-1]["action_horizon"] == 16
    assert fastwam.CALLS[-1]["num_video_frames"] == 5
    # what the adapter has no knob for is refused, naming the key and what it runs
    with pytest.raises(BenchError, match=r"user_vertical sets what this adapter does not run: "
                                         r"data\.train\.concat_multi_camera='vertical' \(it runs "
                                         r"'horizontal'\)"):
        _fastwam(tmp_path, upstream_config="user_vertical")
    # the adapter must match the model the task builds, as upstream decides by its signature
    with pytest.raises(BenchError, match=r"builds StandInFastWAMJoint, whose infer_action takes "
                                         r"num_video_frames \(a joint model\); use --policy "
                                         r"fastwam_joint"):
        _fastwam(tmp_path, upstream_config="libero_joint_2cam224_1e-4")


def test_dreamwam_follows_or_refuses_the_release_config(upstream, tmp_path):
    ckpt, stats = tmp_path / "ck.pt", tmp_path / "libero_stats.json"
    ckpt.write_bytes(b"")
    stats.write_text(json.dumps(STATS))
    mine = tmp_path / "mine.yaml"
    mine.write_text("evaluation:\n  action_horizon: 16\n  video_frames: 17\n  denoising_steps: 4\n"
                    "  replan_steps: 10\n  wait_steps: 30\n  seed: 42\n  rand_device: cpu\n"
                    "  binarize_gripper: true\npreprocessing:\n  image_size: 224\n")
    base = {"checkpoint": str(ckpt), "stats": str(stats), "device": "cpu",
            "upstream_config": str(mine)}
    with pytest.raises(BenchError) as e:
        make_policy("dreamwam", base)
    msg = str(e.value)
    assert msg.startswith(f"dreamwam: {mine} sets evaluation.action_horizon=16, "
                          "evaluation.denoising_steps=4, evaluation.video_frames=17, but this run "
                          "would use horizon=32,num_inference_steps=10,num_video_frames=9")
    assert "--policy-arg horizon=16,num_inference_steps=4,num_video_frames=17 to follow" in msg
    import dreamwam

    assert not [c for c in dreamwam.CALLS if c.get("event") == "build"]
    # the uncond model ignores video frames: only horizon and steps need giving
    with pytest.raises(BenchError, match="horizon=16,num_inference_steps=4 to follow"):
        make_policy("dreamwam_uncond", base)
    pol = make_policy("dreamwam", {**base, "horizon": 16, "num_inference_steps": 4,
                                   "num_video_frames": 17})
    pol.reset(EpisodeInfo("k", "libero_spatial", 0, "stack the blocks", 42, 0))
    assert pol.act(_obs()).shape == (16, 7)
    call = dreamwam.CALLS[-1]
    assert call["action_horizon"] == 16 and call["num_steps"] == 4
    assert call["num_video_latent_frames"] == 5


def test_fastwam_settings_read_as_upstream_reads_them():
    """``upstream_settings`` on plain mappings: upstream's defaults where a key is missing, and
    what a user's edited sim_libero.yaml may set that the adapter has no knob for."""
    from policies.fastwam import upstream_settings

    images = [{"shape": [3, 224, 224]}, {"shape": [3, 224, 224]}]
    cfg = {"data": {"train": {"num_frames": 33, "action_video_freq_ratio": 4,
                              "shape_meta": {"images": images}}}}
    settings, odd = upstream_settings(cfg, joint=True)
    assert odd == []
    assert {f: v for f, (_, v) in settings.items()} == {
        "horizon": 32, "num_inference_steps": 20, "replan_steps": 5, "wait_steps": 5,
        "binarize_gripper": False, "rand_device": "cpu", "num_video_frames": 9, "crop_size": 224}
    cfg["EVALUATION"] = {"action_horizon": 24, "dataset_stats_path": "/data/s.json",
                         "text_cfg_scale": 2.0}
    cfg["data"]["train"]["shape_meta"]["images"] = [{"shape": [3, 224, 224]},
                                                    {"shape": [3, 128, 128]}]
    settings, odd = upstream_settings(cfg, joint=False)
    assert settings["horizon"] == ("EVALUATION.action_horizon", 24)
    assert "crop_size" not in settings and "num_video_frames" not in settings
    assert odd == ["EVALUATION.text_cfg_scale=2.0 (it runs 1.0)",
                   "EVALUATION.dataset_stats_path='/data/s.json' (pass --stats /data/s.json to "
                   "use it: the adapter reads only the file --stats names, or the checkpoint's)",
                   "data.train.shape_meta.images[].shape=[[3, 224, 224], [3, 128, 128]] (it runs "
                   "two square images of one size)"]
