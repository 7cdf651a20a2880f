"""DreamWAM and DreamWAM-uncond (hustvl/DreamWAM), through the shared WAM front end.

Loading follows upstream's ``dreamwam.policy.DreamWAMPolicy``: the release config
(``configs/dreamwam_joint.yaml`` / ``configs/dreamwam_uncond.yaml`` of the source checkout),
``runtime.build_model`` (DreamWAMJoint or DreamWAMUncond by the config's ``setting``),
``runtime.load_model_checkpoint(strict=True)``, the Wan2.2 VAE and the UMT5 context encoder.
Our front end does the rest (images, proprio, prompt, outputs) with the same numbers.

Non-obvious behaviours:
- ``DreamWAMRunner`` wraps the upstream pieces in Fast-WAM's ``infer_action`` call shape, so both
  families share one adapter path and one stand-in contract. Joint adapters pass
  ``num_video_frames`` (9 -> 3 latent frames); the uncond adapter does not (upstream still hands
  3 to ``sample_action``, which the uncond model ignores: it prefills the first frame only).
- The release config's ``evaluation`` block (action_horizon, denoising_steps, video_frames,
  replan/wait steps, gripper, rand_device) and ``preprocessing.image_size`` are compared with the
  run's knobs; a difference is refused unless given as a policy arg (``follow_upstream``). Its
  ``seed`` is not: an unset ``seed`` means the run's seed, 42 for the first, as released.
- Defaults: ``checkpoints/dreamwam_joint.pt`` / ``checkpoints/dreamwam_uncond.pt`` (cwd, then the
  DreamWAM checkout) and the checkout's ``configs/libero_stats.json``.
"""

from __future__ import annotations

from pathlib import Path

from bench.core.errors import BenchError, DependencyNotInstalled
from policies.wam import WamPolicy

INSTALL = "git clone https://github.com/hustvl/DreamWAM && cd DreamWAM && pip install -e ."
WEIGHTS = ("hf download hustvl/DreamWAM dreamwam_joint.pt dreamwam_uncond.pt --local-dir "
           "checkpoints (and Wan2.2-TI2V-5B in pretrained/Wan2.2-TI2V-5B/)")


def upstream_settings(config, joint: bool) -> dict:
    """What upstream's ``DreamWAMPolicy`` takes from the release config (its ``evaluation`` and
    ``preprocessing`` mappings), by WamConfig field; None where the config sets nothing.
    The noise seed is left out: ``seed`` unset means the run's seed (42 for the first)."""
    ev = dict(getattr(config, "evaluation", None) or {})
    pre = dict(getattr(config, "preprocessing", None) or {})
    keys = {"horizon": "action_horizon", "num_inference_steps": "denoising_steps",
            "replan_steps": "replan_steps", "wait_steps": "wait_steps",
            "binarize_gripper": "binarize_gripper", "rand_device": "rand_device"}
    if joint:  # the uncond model ignores the video frames
        keys["num_video_frames"] = "video_frames"
    out = {f: (f"evaluation.{k}", ev.get(k)) for f, k in keys.items()}
    out["crop_size"] = ("preprocessing.image_size", pre.get("image_size"))
    return out


class DreamWAMRunner:
    """The upstream model, VAE and text encoder behind one ``infer_action`` call."""

    def __init__(self, model, vae, text_encoder, device: str, dtype):
        self.model, self.vae, self.text_encoder = model, vae, text_encoder
        self.device, self.dtype = device, dtype

    def infer_action(self, prompt, input_image, action_horizon, proprio=None,
                     num_inference_steps=10, seed=None, rand_device="cpu", num_video_frames=9):
        context, context_mask = self.text_encoder([prompt])
        latents = self.vae.single_encode(input_image.unsqueeze(2), device=str(self.device))
        action = self.model.sample_action(
            first_frame_latents=latents, context=context, context_mask=context_mask,
            proprio=proprio.to(device=self.device, dtype=self.dtype),
            action_horizon=action_horizon, num_video_latent_frames=(num_video_frames - 1) // 4 + 1,
            num_steps=num_inference_steps, seed=seed, rand_device=rand_device)
        return {"action": action[0]}


class DreamWAMPolicy(WamPolicy):
    """DreamWAM (joint video+action denoising, zero flow), paper protocol; needs dreamwam + GPU."""

    name = "dreamwam"
    joint = True
    release = "dreamwam_joint"

    @staticmethod
    def _find(rel: str, root: Path) -> Path:
        """A relative path as given if it exists, else under the DreamWAM checkout."""
        p = Path(rel)
        if p.is_file() or p.is_absolute() or not (root / p).is_file():
            return p
        return root / p

    def load_upstream(self):
        try:
            import dreamwam
            from dreamwam.components import WanContextEncoder, load_wan_vae
            from dreamwam.config import load_release_config
            from dreamwam.runtime import build_model, load_model_checkpoint
        except ImportError as e:
            raise DependencyNotInstalled(f"{self.name} needs the 'dreamwam' package ({e}): "
                                         f"{INSTALL}; weights: {WEIGHTS}") from None
        root = Path(dreamwam.__file__).resolve().parents[1]
        ckpt = self._find(self.cfg.checkpoint or f"checkpoints/{self.release}.pt", root)
        if not ckpt.is_file():
            raise BenchError(f"{self.name}: checkpoint not found: {ckpt}; pass --checkpoint PATH "
                             f"({WEIGHTS})")
        self.checkpoint_path = str(ckpt)
        self.use_stats(str(self._find(self.cfg.stats or "configs/libero_stats.json", root)),
                        " (DreamWAM's configs/libero_stats.json)")
        source = self.cfg.upstream_config or f"configs/{self.release}.yaml"
        config = load_release_config(source)
        self.follow_upstream(source, upstream_settings(config, self.joint))
        pre = config.preprocessing
        for key in ("wan_vae_checkpoint", "wan_text_checkpoint"):
            p = Path(pre[key])
            if not (p.is_file() or p.with_suffix(".safetensors").is_file()):
                raise BenchError(f"{self.name}: {key} not found: {p} ({WEIGHTS})")
        self.check_device()
        model = build_model(config, device=self.cfg.device, dtype=self.dtype)
        load_model_checkpoint(model, ckpt, strict=True)
        vae = load_wan_vae(pre["wan_vae_checkpoint"], device=self.cfg.device, dtype=self.dtype)
        text = WanContextEncoder(pre["wan_text_checkpoint"], pre["wan_tokenizer"],
                                 device=self.cfg.device, dtype=self.dtype,
                                 context_length=int(pre.get("context_length", 128)))
        return DreamWAMRunner(model.eval(), vae, text, self.cfg.device, self.dtype)

    def call_model(self, prompt, image, proprio, seed):
        kwargs = dict(prompt=prompt, input_image=image, action_horizon=self.cfg.horizon,
                      proprio=proprio, num_inference_steps=self.cfg.num_inference_steps,
                      seed=seed, rand_device=self.cfg.rand_device)
        if self.joint:
            kwargs["num_video_frames"] = self.cfg.num_video_frames
        return self.model.infer_action(**kwargs)["action"]


class DreamWAMUncondPolicy(DreamWAMPolicy):
    """DreamWAM-uncond (first frame only, no video rollout); loads dreamwam_uncond.pt."""

    name = "dreamwam_uncond"
    joint = False
    release = "dreamwam_uncond"
