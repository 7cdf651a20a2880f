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
- The composed config is read as upstream's eval reads it (``upstream_settings``): chunk
  ``EVALUATION.action_horizon`` or ``data.train.num_frames - 1``, denoising steps, video frames
  ``(num_frames - 1) // action_video_freq_ratio + 1``, crop, replan, wait, gripper, noise device.
  A value the run would not use is refused unless given as a policy arg (``follow_upstream``);
  keys with no knob here (``FIXED``: guidance, sigma shift, ensembling, vertical stacking) are
  refused when they differ. ``sim_libero.yaml`` lists ``_self_`` after the task, so its own
  ``EVALUATION`` block wins over a task's, as upstream composes it.
"""

from __future__ import annotations

import inspect
from pathlib import Path

from bench.core.errors import BenchError, DependencyNotInstalled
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


# what this adapter runs for the config keys it has no knob for (upstream's eval defaults)
FIXED = {"EVALUATION.sigma_shift": None, "EVALUATION.text_cfg_scale": 1.0,
         "EVALUATION.negative_prompt": "", "EVALUATION.tiled": False,
         "EVALUATION.use_action_ensembler": False, "EVALUATION.env_num": 1,
         "data.train.concat_multi_camera": "horizontal",
         "data.train.processor.num_output_cameras": 2}


def _at(cfg, dotted: str, default=None):
    node = cfg
    for part in dotted.split("."):
        try:
            node = node[part]
        except (KeyError, IndexError, TypeError):
            return default
        if node is None:
            return default
    return node


def upstream_settings(cfg, joint: bool) -> tuple[dict, list[str]]:
    """What upstream's ``eval_libero_single.py`` takes from the composed config ``cfg``, with
    its defaults where a key is missing: ({WamConfig field: (key, value)}, the settings this
    adapter cannot run, each as "key=value (it runs ...)")."""
    frames = _at(cfg, "data.train.num_frames")
    horizon = _at(cfg, "EVALUATION.action_horizon")
    steps = _at(cfg, "EVALUATION.num_inference_steps")
    out = {
        "horizon": ("EVALUATION.action_horizon", int(horizon)) if horizon is not None else
        ("data.train.num_frames-1", None if frames is None else int(frames) - 1),
        "num_inference_steps": ("EVALUATION.num_inference_steps", int(steps)) if steps is not None
        else ("eval_num_inference_steps", int(_at(cfg, "eval_num_inference_steps", 20))),
        "replan_steps": ("EVALUATION.replan_steps", int(_at(cfg, "EVALUATION.replan_steps", 5))),
        "wait_steps": ("EVALUATION.num_steps_wait", int(_at(cfg, "EVALUATION.num_steps_wait", 5))),
        "binarize_gripper": ("EVALUATION.binarize_gripper",
                             bool(_at(cfg, "EVALUATION.binarize_gripper", False))),
        "rand_device": ("EVALUATION.rand_device", str(_at(cfg, "EVALUATION.rand_device", "cpu"))),
    }
    ratio = _at(cfg, "data.train.action_video_freq_ratio")
    if joint and frames is not None and ratio:
        out["num_video_frames"] = ("(data.train.num_frames-1)//action_video_freq_ratio+1",
                                   (int(frames) - 1) // int(ratio) + 1)
    shapes = [list(_at(im, "shape", [])) for im in (_at(cfg, "data.train.shape_meta.images") or [])]
    sizes = {tuple(sh[1:]) for sh in shapes[:2] if len(sh) == 3}
    if len(sizes) == 1 and len(next(iter(sizes))) == 2 and len(set(next(iter(sizes)))) == 1:
        out["crop_size"] = ("data.train.shape_meta.images[].shape", int(next(iter(sizes))[0]))
    odd = [f"{k}={v!r} (it runs {FIXED[k]!r})" for k in FIXED
           if (v := _at(cfg, k, FIXED[k])) != FIXED[k]]
    stats = _at(cfg, "EVALUATION.dataset_stats_path")
    if stats is not None:  # upstream reads these stats first; --stats names a file here
        odd.append(f"EVALUATION.dataset_stats_path={str(stats)!r} (pass --stats {stats} to use "
                   "it: the adapter reads only the file --stats names, or the checkpoint's)")
    if "crop_size" not in out:
        odd.append(f"data.train.shape_meta.images[].shape={shapes[:2]} (it runs two square "
                   "images of one size)")
    return out, odd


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
        source = f"{config_dir}/sim_libero.yaml with task={overrides[0].split('=', 1)[1]}"
        settings, odd = upstream_settings(cfg, self.joint)
        if "stats" in self.given:  # the user named the stats file: the config's is not asked for
            odd = [o for o in odd if not o.startswith("EVALUATION.dataset_stats_path=")]
        if odd:
            raise BenchError(f"{self.name}: {source} sets what this adapter does not run: "
                             + "; ".join(odd))
        self.follow_upstream(source, settings)
        model = instantiate(cfg.model, model_dtype=self.dtype, device=self.cfg.device)
        # upstream's eval passes num_video_frames where infer_action takes it: a joint model
        video = "num_video_frames" in inspect.signature(model.infer_action).parameters
        if video != self.joint:
            other = "fastwam" if self.joint else "fastwam_joint"
            raise BenchError(f"{self.name}: {source} builds {type(model).__name__}, whose "
                             f"infer_action {'takes' if video else 'has no'} num_video_frames "
                             f"(a{' joint' if video else 'n uncond'} model); use --policy {other}"
                             f" or a {'joint' if self.joint else 'uncond'} task")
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
