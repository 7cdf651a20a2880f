"""Stand-ins for the four WAM models: upstream's ``infer_action`` call shapes, ~80 parameters.

Tests only. ``make(policy_name, config)`` is the ``model_factory`` hook of ``policies.wam``. Each
stand-in checks what the front end hands it (shapes, dtype, ranges, prompt) and, when
``$WAM_STANDIN_LOG`` names a file, appends one JSON line per load and per call, so tests in another
process can see what happened. Outputs are normalised actions in [-1, 1], deterministic in the
seed like upstream's ``torch.Generator(rand_device).manual_seed(seed)``.
"""

from __future__ import annotations

import json
import os

import torch

from policies.wam import PROMPT_TEMPLATE


def _log(**event) -> None:
    path = os.environ.get("WAM_STANDIN_LOG")
    if path:
        with open(path, "a") as f:
            f.write(json.dumps(event) + "\n")


class _StandIn(torch.nn.Module):
    def __init__(self, policy: str, config):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.head = torch.nn.Linear(11, 7)
        with torch.no_grad():
            self.head.weight.copy_(torch.randn(7, 11, generator=g) * 0.3)
            self.head.bias.zero_()
        self.policy, self.cfg = policy, config
        self.calls: list[dict] = []
        _log(event="load", policy=policy, model=type(self).__name__)

    def _run(self, prompt, input_image, action_horizon, proprio, seed, rand_device, **extra):
        size = self.cfg.crop_size
        assert tuple(input_image.shape) == (1, 3, size, 2 * size), input_image.shape
        assert float(input_image.min()) >= -1.0 and float(input_image.max()) <= 1.0
        assert tuple(proprio.shape) == (1, 8) and float(proprio.abs().max()) <= 5.0
        assert prompt.startswith(PROMPT_TEMPLATE.split("{")[0]), prompt
        feat = torch.cat([proprio[0].float(), input_image.float().mean(dim=(0, 2, 3))])
        noise = torch.randn(action_horizon, 7, generator=torch.Generator(rand_device).manual_seed(
            int(seed)))
        action = torch.tanh(self.head(feat)[None] + 0.5 * noise)
        call = dict(event="call", policy=self.policy, model=type(self).__name__, seed=int(seed),
                    image_shape=list(input_image.shape), image_dtype=str(input_image.dtype),
                    proprio_dtype=str(proprio.dtype), prompt=prompt,
                    proprio=[round(float(x), 6) for x in proprio[0]],
                    action_horizon=action_horizon, **extra)
        self.calls.append(call)
        _log(**call)
        return {"action": action}


class StandInFastWAM(_StandIn):
    """Fast-WAM's call shape (no video rollout)."""

    def infer_action(self, prompt, input_image, action_horizon, proprio=None, context=None,
                     context_mask=None, negative_prompt=None, text_cfg_scale=1.0,
                     num_inference_steps=20, sigma_shift=None, seed=None, rand_device="cpu",
                     tiled=False):
        return self._run(prompt, input_image, action_horizon, proprio, seed, rand_device,
                         num_inference_steps=num_inference_steps)


class StandInFastWAMJoint(_StandIn):
    """Fast-WAM-Joint's call shape: ``num_video_frames`` is required (4k + 1)."""

    def infer_action(self, prompt, input_image, action_horizon, num_video_frames, proprio=None,
                     context=None, context_mask=None, negative_prompt=None, text_cfg_scale=1.0,
                     num_inference_steps=20, sigma_shift=None, seed=None, rand_device="cpu",
                     tiled=False):
        assert num_video_frames % 4 == 1
        return self._run(prompt, input_image, action_horizon, proprio, seed, rand_device,
                         num_inference_steps=num_inference_steps,
                         num_video_frames=num_video_frames)


class StandInDreamWAMUncond(_StandIn):
    """policies.dreamwam.DreamWAMRunner's call shape, uncond (first frame only)."""

    def infer_action(self, prompt, input_image, action_horizon, proprio=None,
                     num_inference_steps=10, seed=None, rand_device="cpu"):
        return self._run(prompt, input_image, action_horizon, proprio, seed, rand_device,
                         num_inference_steps=num_inference_steps)


class StandInDreamWAMJoint(_StandIn):
    """policies.dreamwam.DreamWAMRunner's call shape, joint (video latents denoised too)."""

    def infer_action(self, prompt, input_image, action_horizon, num_video_frames, proprio=None,
                     num_inference_steps=10, seed=None, rand_device="cpu"):
        assert num_video_frames % 4 == 1
        return self._run(prompt, input_image, action_horizon, proprio, seed, rand_device,
                         num_inference_steps=num_inference_steps,
                         num_video_frames=num_video_frames)


STANDINS = {"fastwam": StandInFastWAM, "fastwam_joint": StandInFastWAMJoint,
            "dreamwam": StandInDreamWAMJoint, "dreamwam_uncond": StandInDreamWAMUncond}


def make(policy: str, config):
    return STANDINS[policy](policy, config)
