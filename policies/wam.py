"""The world-action-model (WAM) front end, written once for Fast-WAM and DreamWAM.

Reproduces the evaluation code of both papers: images, proprio, stats, prompt, de-normalisation,
gripper conversion, chunking and noise seeding. ``WamPolicy`` is the adapter base class;
``policies.fastwam`` and ``policies.dreamwam`` only load the upstream model and call it.

Non-obvious behaviours:
- No rotation by default: ``bench.env`` already rotates both cameras 180 degrees, which is what
  upstream's eval loop does before its preprocessing. ``rotate=True`` is for raw MuJoCo frames.
- The resize is PIL bilinear (it antialiases when it shrinks) by the larger scale, rounded, then
  a centre crop: 256x256 -> 224x224 with nothing cropped.
- The [-1, 1] scaling happens *after* the cast to the model dtype (``x * (2/255) - 1`` in bf16),
  as upstream does, so bf16 inputs carry bf16 rounding (128 -> 0.0078125, not 0.0039).
- Upstream seeds the noise with its run seed (42) on every call (``seed_mode=fixed_per_call``;
  here the episode's run seed, so ``--seeds 2`` samples with 42, then 43), so repeated trials of
  one init state are not independent; ``per_episode`` draws one seed stream per episode.
- ``act`` returns the whole 32-step chunk; the episode loop executes the run's replan steps of it,
  as upstream's loop executes ``action_chunk[:replan_steps]``. The wait steps, step limits and
  replan come from the ``fastwam`` protocol (30 wait steps, 400/700 steps, replan 10);
  ``bench run --wait-steps/--replan-steps/--max-steps`` change them, and the policy args
  ``replan_steps`` and ``wait_steps`` are the same knobs (``protocol_overrides`` hands them to
  the runner; the flags win), so what the manifest records is what runs.
- The upstream config (Fast-WAM's hydra task, DreamWAM's release yaml) is read for the knobs it
  sets (horizon, denoising steps, video frames, crop, replan, wait, gripper, noise device). A
  knob it sets otherwise than this run would is refused in one line unless the policy arg was
  given (``follow_upstream``): the run never silently overrides a user's config, and what the
  manifest records stays what runs.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import zlib
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from bench.core.errors import BenchError, DependencyNotInstalled
from policies.base import EpisodeInfo, Policy

PROMPT_TEMPLATE = ("A video recorded from a robot's point of view executing the following "
                   "instruction: {task}")
SEED_MODES = ("fixed_per_call", "per_episode")
DTYPES = ("auto", "bfloat16", "float16", "float32")
STATE_DIM, ACTION_DIM = 8, 7


# --- images -------------------------------------------------------------------------------------
def _pil():
    try:
        from PIL import Image
    except ImportError:
        raise DependencyNotInstalled("The WAM front end needs Pillow: pip install pillow") from None
    return Image


def center_crop_resize(img: np.ndarray, size: int = 224) -> np.ndarray:
    """uint8 [H, W, 3] -> uint8 [size, size, 3]: bilinear resize by the larger scale, crop."""
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"camera image must be uint8 [H, W, 3], got {a.dtype} {list(a.shape)}")
    Image = _pil()
    pil = Image.fromarray(np.ascontiguousarray(a))
    w, h = pil.size
    scale = max(size / w, size / h)
    pil = pil.resize((round(w * scale), round(h * scale)), resample=Image.Resampling.BILINEAR)
    left, top = max((pil.size[0] - size) // 2, 0), max((pil.size[1] - size) // 2, 0)
    return np.asarray(pil.crop((left, top, left + size, top + size)), dtype=np.uint8)


def model_image(agentview: np.ndarray, wrist: np.ndarray, size: int = 224,
                rotate: bool = False) -> np.ndarray:
    """The two cameras as one uint8 [size, 2*size, 3] image: [agentview | wrist]."""
    if rotate:
        agentview, wrist = agentview[::-1, ::-1], wrist[::-1, ::-1]
    return np.concatenate([center_crop_resize(agentview, size), center_crop_resize(wrist, size)],
                          axis=1)


def image_tensor(rgb: np.ndarray, device: str = "cpu", dtype: Any = None):
    """uint8 [H, W, 3] -> torch [1, 3, H, W] in [-1, 1], scaled in ``dtype`` after the cast."""
    import torch

    dtype = dtype or torch.float32
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).unsqueeze(0)
    x = x.to(device=device, dtype=dtype)
    return x * (2.0 / 255.0) - 1.0


# --- proprio and stats --------------------------------------------------------------------------
def quat2axisangle(quat) -> np.ndarray:
    """xyzw quaternion -> axis-angle [3] (robosuite's formula; does not mutate its input)."""
    q = np.array(quat, dtype=np.float64)
    q[3] = min(max(q[3], -1.0), 1.0)
    den = math.sqrt(max(1.0 - q[3] * q[3], 0.0))
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * math.acos(q[3]) / den


def axisangle2quat(aa) -> np.ndarray:
    """axis-angle [3] -> xyzw quaternion (the inverse of ``quat2axisangle``)."""
    aa = np.asarray(aa, dtype=np.float64)
    angle = float(np.linalg.norm(aa))
    if math.isclose(angle, 0.0):
        return np.array([0.0, 0.0, 0.0, 1.0])
    return np.concatenate([aa / angle * math.sin(angle / 2), [math.cos(angle / 2)]])


def proprio_state(obs: dict, dtype=np.float32) -> np.ndarray:
    """[8]: eef position (3), axis-angle of the eef quaternion (3), gripper qpos (2)."""
    return np.concatenate([np.asarray(obs["eef_pos"], dtype=np.float64),
                           quat2axisangle(obs["eef_quat"]),
                           np.asarray(obs["gripper_qpos"], dtype=np.float64)]).astype(dtype)


class MinMax:
    """Upstream's min/max normaliser: to [-1, 1], clamped to +-5; a range < 1e-4 only shifts."""

    def __init__(self, lo, hi, tol: float = 1e-4, clamp: float = 5.0):
        lo, hi = np.asarray(lo, dtype=np.float32), np.asarray(hi, dtype=np.float32)
        rng = hi - lo
        tiny = rng < tol
        rng = np.where(tiny, np.float32(2), rng).astype(np.float32)
        self.scale = (np.float32(2) / rng).astype(np.float32)
        self.offset = np.where(tiny, -lo, np.float32(-1) - self.scale * lo).astype(np.float32)
        self.clamp = np.float32(clamp)

    def normalize(self, x) -> np.ndarray:
        y = np.asarray(x, dtype=np.float32) * self.scale + self.offset
        return np.clip(y, -self.clamp, self.clamp).astype(np.float32)

    def denormalize(self, y) -> np.ndarray:
        return ((np.asarray(y, dtype=np.float32) - self.offset) / self.scale).astype(np.float32)


def _minmax(section: Any, width: int, path: str, fmt: str) -> MinMax:
    lo, hi = section
    if len(lo) != width or len(hi) != width:
        raise BenchError(f"Stats file {path} ({fmt}): expected width {width}, got "
                         f"{len(lo)} min / {len(hi)} max values")
    return MinMax(lo, hi)


def load_stats(path: str) -> tuple[MinMax, MinMax, str]:
    """(state normaliser, action normaliser, format) from a Fast-WAM or a DreamWAM stats file."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BenchError(f"Stats file not found: {path} (pass --stats PATH)") from None
    except (OSError, ValueError) as e:
        raise BenchError(f"Stats file {path} is not readable JSON: {e}") from None
    try:
        st, ac = data["state"], data["action"]
        if "min" in st and "min" in ac:  # DreamWAM libero_stats.json
            fmt, st, ac = "dreamwam", (st["min"], st["max"]), (ac["min"], ac["max"])
        else:  # Fast-WAM dataset_stats.json: {"state": {"default": {"global_min", ...}}}
            st = st["default"] if "default" in st else next(iter(st.values()))
            ac = ac["default"] if "default" in ac else next(iter(ac.values()))
            fmt = "fastwam"
            st, ac = (st["global_min"], st["global_max"]), (ac["global_min"], ac["global_max"])
    except (KeyError, TypeError, AttributeError, StopIteration):
        raise BenchError(
            f"Unknown stats format in {path}: expected Fast-WAM dataset_stats.json "
            '({"state": {"default": {"global_min", "global_max"}}, "action": ...}) or DreamWAM '
            'libero_stats.json ({"state": {"min", "max"}, "action": {"min", "max"}})') from None
    return _minmax(st, STATE_DIM, path, fmt), _minmax(ac, ACTION_DIM, path, fmt), fmt


# --- outputs, prompt, seeds ---------------------------------------------------------------------
def prompt_for(instruction: str) -> str:
    return PROMPT_TEMPLATE.format(task=instruction)


def gripper_to_env(chunk: np.ndarray, binarize: bool = True) -> np.ndarray:
    """Model gripper g in [0, 1] (1 = open) -> env gripper -(2g - 1) (+1 = close), then sign."""
    out = np.array(chunk, dtype=np.float32)
    out[:, -1] = -(out[:, -1] * 2.0 - 1.0)
    if binarize:
        out[:, -1] = np.sign(out[:, -1])
    return out


class NoiseSeeds:
    """The ``seed`` passed to every model call: fixed (upstream) or one stream per episode.

    ``fixed_per_call`` passes the run's seed (the episode's ``seed``: 42, then 43 with
    ``--seeds 2``) to every call, as upstream passes its ``cfg.seed``; a ``seed`` policy arg
    pins one value for every run seed instead. Streams and fixed seeds are keyed by episode
    (``obs["episode_key"]``), because a worker may step several episodes in lockstep with one
    policy; without a key the latest reset's is used.
    """

    #: episodes whose streams are kept: more than ever run at once on one instance (a policy
    #: actor shared by many env actors, each stepping K envs); a few MB at most
    MAX_STREAMS = 4096

    def __init__(self, mode: str = "fixed_per_call", seed: int | None = None):
        self.mode, self.seed = mode, (None if seed is None else int(seed))
        self._streams: dict[str, tuple[int, np.random.Generator]] = {}
        base = 42 if self.seed is None else self.seed
        self._latest = (base, np.random.default_rng(base))

    def reset(self, episode: EpisodeInfo) -> None:
        base = episode.seed if self.seed is None else self.seed
        # the episode key too: LIBERO-Plus's ~250 variants of a base task all start from init
        # state 0, and must not share one stream
        self._latest = (base, np.random.default_rng(np.random.SeedSequence(
            [base, episode.seed, episode.task_id, episode.init_state,
             zlib.crc32(episode.task_suite.encode()), zlib.crc32(episode.episode_key.encode())])))
        self._streams.pop(episode.episode_key, None)  # a retry: newest, so evicted last
        self._streams[episode.episode_key] = self._latest
        while len(self._streams) > self.MAX_STREAMS:
            self._streams.pop(next(iter(self._streams)))

    def next(self, episode_key: str | None = None) -> int:
        if episode_key is None:  # a caller without episodes (bench serve): the latest reset's
            base, stream = self._latest
        elif episode_key in self._streams:
            base, stream = self._streams[episode_key]
        else:  # never another episode's stream: that would change its noise silently
            raise RuntimeError(f"no noise stream for episode {episode_key}: reset() was not "
                               f"called for it, or over {self.MAX_STREAMS} episodes ran at once")
        if self.mode == "fixed_per_call":
            return base
        return int(stream.integers(0, 2**31))


# --- configuration ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class WamConfig:
    """Every knob of the Fast-WAM / DreamWAM protocol; defaults are the papers'."""

    checkpoint: str | None = None
    stats: str | None = None
    device: str = "cuda"
    dtype: str = "auto"  # bf16 on cuda, fp32 on cpu (upstream)
    horizon: int = 32
    replan_steps: int = 10
    num_inference_steps: int = 10
    wait_steps: int = 30
    num_video_frames: int = 9
    #: the noise seed of every call; None: the run's seed (42, 43, ...), as upstream's cfg.seed
    seed: int | None = None
    seed_mode: str = "fixed_per_call"
    binarize_gripper: bool = True
    rotate: bool = False
    crop_size: int = 224
    rand_device: str = "cpu"
    #: "module:attr" callable (policy_name, WamConfig) -> model with upstream's infer_action
    model_factory: str | None = None
    #: Fast-WAM hydra task name / DreamWAM release config yaml (default: the policy's own)
    upstream_config: str | None = None

    def __post_init__(self):
        for k in ("horizon", "replan_steps", "num_inference_steps", "crop_size"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"{k} must be >= 1, got {getattr(self, k)}")
        if self.replan_steps > self.horizon:
            raise ValueError(f"replan_steps ({self.replan_steps}) exceeds horizon ({self.horizon})")
        if self.wait_steps < 0:
            raise ValueError(f"wait_steps must be >= 0, got {self.wait_steps}")
        if self.num_video_frames < 1 or (self.num_video_frames - 1) % 4:
            raise ValueError(f"num_video_frames must be 4k+1 (e.g. 9), got {self.num_video_frames}")
        if self.seed_mode not in SEED_MODES:
            raise ValueError(f"seed_mode must be one of {', '.join(SEED_MODES)}, got "
                             f"{self.seed_mode!r}")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {', '.join(DTYPES)}, got {self.dtype!r}")
        if self.crop_size % 16:
            raise ValueError(f"crop_size must be a multiple of 16, got {self.crop_size}")

    @classmethod
    def from_kwargs(cls, config: dict) -> "WamConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(config) - fields)
        if bad:
            raise ValueError(f"unknown policy arg(s) {', '.join(bad)}; valid: "
                             f"{', '.join(sorted(fields))}")
        return cls(**config)


def load_factory(target: str):
    module, sep, attr = target.partition(":")
    if not sep:
        raise BenchError(f"model_factory must be 'module:attr', got {target!r}")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise BenchError(f"model_factory {target!r} cannot be imported: {e}") from None


# --- the adapter base ---------------------------------------------------------------------------
class WamPolicy(Policy):
    """Base of the four WAM adapters: load once, then preprocess, call, postprocess."""

    protocol = "fastwam"
    image_size = 256
    #: per-episode state is the noise stream, keyed by episode (NoiseSeeds): one loaded model
    #: may serve many env actors (--ray-policy-actors)
    shareable = True
    #: True for the joint (video-rollout) path, which passes ``num_video_frames``
    joint: ClassVar[bool] = False

    @classmethod
    def config_keys(cls) -> frozenset:
        return frozenset(f.name for f in dataclasses.fields(WamConfig))

    def __init__(self, **config: Any):
        self.cfg = WamConfig.from_kwargs(config)
        self.given = frozenset(config)  # the args the user set (they win over upstream's config)
        super().__init__(**{k: v for k, v in dataclasses.asdict(self.cfg).items()
                            if v is not None})
        try:
            import torch
        except ImportError:
            raise DependencyNotInstalled(f"{self.name} needs PyTorch: pip install torch") from None
        self.torch = torch
        dt = self.cfg.dtype
        if dt == "auto":
            dt = "bfloat16" if self.cfg.device.startswith("cuda") else "float32"
        self.dtype = getattr(torch, dt)
        if self.cfg.model_factory:
            self.use_stats(self.cfg.stats)
            self.check_device()
            self.model = load_factory(self.cfg.model_factory)(self.name, self.cfg)
        else:  # checks package, checkpoint, stats, then the device, before building anything
            self.model = self.load_upstream()
        self.seeds = NoiseSeeds(self.cfg.seed_mode, self.cfg.seed)
        self.last_chunk: np.ndarray | None = None

    # Subclasses: check package and checkpoint, use_stats(), check_device(), build; call it.
    def load_upstream(self):
        raise NotImplementedError

    def call_model(self, prompt: str, image, proprio, seed: int):
        raise NotImplementedError

    def follow_upstream(self, source: str, settings: dict[str, tuple[str, Any]]) -> None:
        """Refuse a run whose knobs differ from what the upstream config ``source`` sets.
        ``settings``: WamConfig field -> (the config's key, its value; None where it sets none).
        A field given as a policy arg is the user's choice and is not compared."""
        diff = []
        for field, (key, value) in settings.items():
            if value is None or field in self.given:
                continue
            ours = getattr(self.cfg, field)
            if value != ours:
                diff.append((field, key, value, ours))
        if diff:
            sets = ", ".join(f"{key}={v}" for _, key, v, _ in diff)
            follow = ",".join(f"{f}={v}" for f, _, v, _ in diff)
            keep = ",".join(f"{f}={o}" for f, _, _, o in diff)
            raise BenchError(f"{self.name}: {source} sets {sets}, but this run would use "
                             f"{keep} (the paper's); pass --policy-arg {follow} to follow it, or "
                             f"--policy-arg {keep} to keep the paper's")

    def check_device(self) -> None:
        if self.cfg.device.startswith("cuda") and not self.torch.cuda.is_available():
            raise BenchError(f"{self.name}: device {self.cfg.device!r} asked for but no CUDA GPU "
                             "is visible; run on a GPU machine or pass --device cpu (very slow)")

    def use_stats(self, path: str | None, hint: str = "") -> None:
        if not path:
            raise BenchError(f"{self.name}: no stats file; pass --stats PATH{hint}")
        if not Path(path).is_file():
            raise BenchError(f"{self.name}: stats file not found: {path} (pass --stats PATH{hint})")
        self.stats_path = str(path)
        self.state_norm, self.action_norm, self.stats_format = load_stats(self.stats_path)

    @classmethod
    def protocol_overrides(cls, config: dict) -> dict:
        """Runner knobs given as policy args (``wait_steps``, ``replan_steps``) for bench run."""
        out = {}
        for k, low in (("wait_steps", 0), ("replan_steps", 1)):
            if k in config:
                v = config[k]
                if type(v) is not int or v < low:
                    raise BenchError(f"--policy-arg {k}={v!r}: must be a whole number >= {low}")
                out[k] = v
        return out

    def reset(self, episode: EpisodeInfo) -> None:
        self.seeds.reset(episode)

    def act(self, obs: dict) -> np.ndarray:
        rgb = model_image(obs["agentview_image"], obs["wrist_image"], self.cfg.crop_size,
                          self.cfg.rotate)
        image = image_tensor(rgb, self.cfg.device, self.dtype)
        proprio = self.torch.from_numpy(self.state_norm.normalize(proprio_state(obs))[None])
        with self.torch.no_grad():
            out = self.call_model(prompt_for(obs["instruction"]), image, proprio,
                                  self.seeds.next(obs.get("episode_key")))
        return self.postprocess(out)

    def postprocess(self, action) -> np.ndarray:
        """Normalised model output [T, 7] (or [1, T, 7]) -> env actions, the whole chunk."""
        if hasattr(action, "detach"):
            action = action.detach().float().cpu().numpy()
        a = np.asarray(action, dtype=np.float32)
        if a.ndim == 3 and a.shape[0] == 1:
            a = a[0]
        if a.ndim != 2 or a.shape[1] != ACTION_DIM or a.shape[0] < self.cfg.replan_steps:
            raise ValueError(f"{self.name} model returned actions of shape {list(a.shape)}, "
                             f"expected [{self.cfg.horizon}, {ACTION_DIM}]")
        # NaN / inf pass through: the episode loop ends the episode as the policy's failure
        # (invalid_action), as upstream's loop would count it, instead of an error row
        a = gripper_to_env(self.action_norm.denormalize(a), self.cfg.binarize_gripper)
        self.last_chunk = a
        return a  # the whole chunk: the loop executes the run's replan_steps of it

    def metadata(self) -> dict:
        md = super().metadata()
        md.update(stats_format=self.stats_format, model=type(self.model).__name__,
                  dtype=str(self.dtype).replace("torch.", ""), stats_path=self.stats_path,
                  checkpoint_path=getattr(self, "checkpoint_path", None))
        return md

    def close(self) -> None:
        self.model = None
