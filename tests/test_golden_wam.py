"""The WAM front end (policies/wam.py, policies/fastwam.py) against Fast-WAM's own eval code.

tests/fixtures/golden/wam/fastwam.json holds what FastWAM 45d8e14's
``experiments/libero/eval_libero_single.py::_predict_action_chunk`` did (its own functions:
get_libero_image, _center_crop_resize, _extract_sim_state with quat2axisangle, the
LinearNormalizer built by load_dataset_stats_from_json, _denormalize_action, the gripper flip
and binarisation) on the golden render (raw frames, as robosuite gives them), three proprio
states and one fixed normalised action chunk, with a model whose ``infer_action`` recorded its
arguments: the model image (PNG, and the float tensor's SHA-256 in float32 and bfloat16), the
normalised proprio, the kwargs and the env actions.
Tolerance: exact for all (same float32 / bfloat16 operations in the same order).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from policies import wam

GOLDEN = Path(__file__).resolve().parent / "fixtures" / "golden"
DATA = json.loads((GOLDEN / "wam" / "fastwam.json").read_text(encoding="utf-8"))
STATS = GOLDEN / "wam" / "fastwam_dataset_stats.json"


def _png(path: Path) -> np.ndarray:
    return np.ascontiguousarray(cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1])


def _sha(t) -> str:
    if isinstance(t, torch.Tensor):
        t = t.detach().cpu()
        if t.dtype == torch.bfloat16:
            t = t.view(torch.int16)
        t = t.numpy()
    return hashlib.sha256(np.ascontiguousarray(t).tobytes()).hexdigest()


def _obs(i: int) -> dict:
    pos, quat, grip = DATA["states"][i]
    return {"eef_pos": np.array(pos), "eef_quat": np.array(quat), "gripper_qpos": np.array(grip)}


def _images():
    """The harness's upright frames: the render the fixture's raw frames are flips of."""
    agent = _png(GOLDEN / "noise" / "input_256.png")
    wrist = _png(GOLDEN / "wam" / "wrist_256.png")
    return agent, wrist


CASES = DATA["cases"]


def test_model_image_is_upstreams():
    agent, wrist = _images()
    np.testing.assert_array_equal(wam.model_image(agent, wrist, 224),
                                  _png(GOLDEN / "wam" / "fastwam_model_image.png"))


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_image_tensor_is_upstreams(dtype):
    agent, wrist = _images()
    x = wam.image_tensor(wam.model_image(agent, wrist, 224), "cpu", getattr(torch, dtype))
    case = next(c for c in CASES if c["dtype"] == dtype)
    assert list(x.shape) == case["image_shape"] and str(x.dtype) == case["image_dtype"]
    assert _sha(x) == case["image_sha256"]


@pytest.mark.parametrize("i", range(3))
def test_proprio_is_upstreams(i):
    state_norm, _, fmt = wam.load_stats(str(STATS))
    assert fmt == "fastwam"
    got = state_norm.normalize(wam.proprio_state(_obs(i)))[None]
    want = np.array(next(c for c in CASES if c["state"] == i)["proprio"], np.float32)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("binarize", [True, False])
def test_env_actions_are_upstreams(binarize):
    _, action_norm, _ = wam.load_stats(str(STATS))
    a = np.array(DATA["model_actions"], np.float32)
    got = wam.gripper_to_env(action_norm.denormalize(a), binarize)
    case = next(c for c in CASES if c["binarize_gripper"] is binarize)
    np.testing.assert_array_equal(got, np.array(case["env_actions"], np.float32))
    assert _sha(got) == case["env_actions_sha256"]


def test_infer_action_gets_upstreams_arguments():
    from policies.fastwam import FastWAMPolicy

    class Model:
        def infer_action(self, **kw):
            self.kw = kw
            return {"action": None}

    pol = object.__new__(FastWAMPolicy)  # only call_model: no package, checkpoint or GPU
    pol.cfg, pol.model = wam.WamConfig(device="cpu"), Model()
    pol.call_model(wam.prompt_for(DATA["prompt"]), "IMAGE", "PROPRIO", 42)
    kw = dict(pol.model.kw)
    assert kw.pop("input_image") == "IMAGE" and kw.pop("proprio") == "PROPRIO"
    assert kw == CASES[0]["kwargs"]
