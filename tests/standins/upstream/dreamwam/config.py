"""Stand-in for ``dreamwam.config.load_release_config``."""

from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parents[1]


def load_release_config(path):
    name = Path(path).stem
    return SimpleNamespace(
        name=name, setting="uncond" if name.endswith("uncond") else "joint",
        preprocessing={"wan_vae_checkpoint": ROOT / "pretrained/Wan2.2_VAE.pth",
                       "wan_text_checkpoint": ROOT / "pretrained/models_t5_umt5-xxl-enc-bf16.pth",
                       "wan_tokenizer": ROOT / "pretrained/google/umt5-xxl",
                       "context_length": 128, "image_size": 224})
