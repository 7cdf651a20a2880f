"""Stand-in for ``dreamwam.config.load_release_config``: the released configs' evaluation and
preprocessing values (configs/dreamwam_joint.yaml, configs/dreamwam_uncond.yaml); a path to a
YAML file that exists is read for its ``evaluation`` and ``preprocessing.image_size`` instead."""

from pathlib import Path
from types import SimpleNamespace

import yaml

ROOT = Path(__file__).resolve().parents[1]
RELEASED = {"action_horizon": 32, "video_frames": 9, "denoising_steps": 10, "replan_steps": 10,
            "wait_steps": 30, "resolution": 256, "seed": 42, "rand_device": "cpu",
            "binarize_gripper": True}


def load_release_config(path):
    evaluation, image_size = dict(RELEASED), 224
    if Path(path).is_file():
        payload = yaml.safe_load(Path(path).read_text())
        evaluation = dict(payload.get("evaluation") or {})
        image_size = (payload.get("preprocessing") or {}).get("image_size")
    name = Path(path).stem
    return SimpleNamespace(
        name=name, setting="uncond" if name.endswith("uncond") else "joint",
        evaluation=evaluation,
        preprocessing={"wan_vae_checkpoint": ROOT / "pretrained/Wan2.2_VAE.pth",
                       "wan_text_checkpoint": ROOT / "pretrained/models_t5_umt5-xxl-enc-bf16.pth",
                       "wan_tokenizer": ROOT / "pretrained/google/umt5-xxl",
                       "context_length": 128, "image_size": image_size})
