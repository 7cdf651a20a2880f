"""Fast-WAM and Fast-WAM-Joint (github yuantianyuan01/FastWAM), through the shared WAM front end.

Loading follows upstream's ``experiments/libero/eval_libero_single.py``: hydra config
``sim_libero`` from the source checkout's ``configs/`` with the LIBERO task
(``libero_uncond_2cam224_1e-4`` / ``libero_joint_2cam224_1e-4``), the text encoder loaded, the
video DiT not pre-loaded, then ``model.load_checkpoint(ckpt)``. The frozen Wan2.2 VAE / UMT5 files
are found by upstream's own loader (``$DIFFSYNTH_MODEL_BASE_PATH`` or ``./checkpoints``).

Non-obvious behaviours:
- The stats file defaults to ``<ckpt stem>_dataset_stats.json`` beside the checkpoint (the hub's
  name) or ``dataset_stats.json`` in one of its first four parent directories (upstream's rule).
- No official Fast-WAM-Joint checkpoint exists: ``fastwam_joint`` needs ``--checkpoint``.
- ``model_factory=module:attr`` replaces the upstream loader (tests use a tiny stand-in).
"""

from __future__ import annotations

from pathlib import Path

from bench.errors import BenchError, DependencyNotInstalled
from policies.wam import WamPolicy

INSTALL = ("git clone https://github.com/yuantianyuan01/FastWAM && cd FastWAM && pip install -e . "
           "(Fast-WAM is not on PyPI)")
WEIGHTS = "hub yuanty/fastwam: libero_uncond_2cam224.pt + libero_uncond_2cam224_dataset_stats.json"


def default_stats(checkpoint: Path) -> Path | None:
    beside = checkpoint.with_name(f"{checkpoint.stem}_dataset_stats.json")
    if beside.is_file():
        return beside
    for parent in list(checkpoint.resolve().parents)[:4]:
        if (parent / "dataset_stats.json").is_file():
            return parent / "dataset_stats.json"
    return None


class FastWAMPolicy(WamPolicy):
    """Fast-WAM (uncond: no video rollout), the paper's protocol; needs fastwam and a GPU."""

    name = "fastwam"
    joint = False
    task = "libero_uncond_2cam224_1e-4"
    default_checkpoint: str | None = "checkpoints/libero_uncond_2cam224.pt"

    def load_upstream(self):
        try:
            import fastwam
        except ImportError:
            raise DependencyNotInstalled(f"{self.name} needs the 'fastwam' package: {INSTALL}; "
                                         f"weights: {WEIGHTS}") from None
        ckpt = self.cfg.checkpoint or self.default_checkpoint
        if not ckpt:
            raise BenchError(f"{self.name} needs --checkpoint PATH (no official joint checkpoint "
                             "exists; bring one trained with libero_joint_2cam224_1e-4)")
        ckpt = Path(ckpt)
        if not ckpt.is_file():
            raise BenchError(f"{self.name}: checkpoint not found: {ckpt}; pass --checkpoint PATH "
                             f"({WEIGHTS})")
        self.checkpoint_path = str(ckpt)
        stats = self.cfg.stats or default_stats(ckpt)
        self.use_stats(str(stats) if stats else None,
                        f" (the checkpoint's dataset_stats.json; {WEIGHTS})")
        self.check_device()
        return self._build(Path(fastwam.__file__).resolve().parents[2] / "configs", ckpt)

    def _build(self, config_dir: Path, ckpt: Path):
        try:
            from hydra import compose, initialize_config_dir
            from hydra.utils import instantiate
        except ImportError:
            raise DependencyNotInstalled("fastwam needs hydra-core (pip install -e . in the "
                                         "FastWAM checkout installs it)") from None
        if not (config_dir / "sim_libero.yaml").is_file():
            raise BenchError(f"{self.name}: {config_dir}/sim_libero.yaml not found; install "
                             f"fastwam from a source checkout: {INSTALL}")
        overrides = [f"task={self.cfg.upstream_config or self.task}",
                     "model.load_text_encoder=true", "model.skip_dit_load_from_pretrain=true",
                     "model.action_dit_pretrained_path=null"]
        with initialize_config_dir(config_dir=str(config_dir), version_base=None):
            cfg = compose(config_name="sim_libero", overrides=overrides)
        model = instantiate(cfg.model, model_dtype=self.dtype, device=self.cfg.device)
        model.load_checkpoint(str(ckpt))
        return model.to(self.cfg.device).eval()

    def call_model(self, prompt, image, proprio, seed):
        kwargs = dict(prompt=prompt, input_image=image, action_horizon=self.cfg.horizon,
                      proprio=proprio, negative_prompt="", text_cfg_scale=1.0,
                      num_inference_steps=self.cfg.num_inference_steps, sigma_shift=None,
                      seed=seed, rand_device=self.cfg.rand_device, tiled=False)
        if self.joint:
            kwargs["num_video_frames"] = self.cfg.num_video_frames
        return self.model.infer_action(**kwargs)["action"]


class FastWAMJointPolicy(FastWAMPolicy):
    """Fast-WAM-Joint (denoises 9 future video frames with the action); bring your checkpoint."""

    name = "fastwam_joint"
    joint = True
    task = "libero_joint_2cam224_1e-4"
    default_checkpoint = None
