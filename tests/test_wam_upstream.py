"""The adapters' upstream loading path, against stand-ins of the dreamwam and fastwam packages."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from bench.errors import BenchError, DependencyNotInstalled
from policies import make_policy
from policies.base import EpisodeInfo

UPSTREAM = Path(__file__).resolve().parent / "standins" / "upstream"
STATS = {"state": {"min": [-1.0] * 8, "max": [1.0] * 8},
         "action": {"min": [-1.0] * 6 + [0.0], "max": [1.0] * 7}}


@pytest.fixture
def upstream(monkeypatch):
    import torch  # noqa: F401
    monkeypatch.syspath_prepend(str(UPSTREAM))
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
    with pytest.raises((DependencyNotInstalled, BenchError), match="hydra-core|sim_libero"):
        make_policy("fastwam", {"checkpoint": str(ckpt), "device": "cpu"})
