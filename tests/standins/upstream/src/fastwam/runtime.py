"""Stand-in for ``fastwam.runtime`` (the ``_target_`` of configs/model/fastwam*.yaml)."""

import torch

from fastwam import CALLS


class StandInFastWAM(torch.nn.Module):
    """Upstream's uncond call shape: no num_video_frames (the adapter checks the signature, as
    upstream's eval does)."""

    def load_checkpoint(self, path):
        CALLS.append(dict(event="load", path=str(path)))

    def infer_action(self, *, prompt, input_image, action_horizon, proprio, negative_prompt,
                     text_cfg_scale, num_inference_steps, sigma_shift, seed, rand_device, tiled):
        return self._call(locals())

    def _call(self, kw):
        """Record the call's arguments (images and proprio by shape); seeded random actions."""
        kw = {k: v for k, v in kw.items() if k not in ("self", "__class__", "prompt")}
        image, proprio = kw.pop("input_image"), kw.pop("proprio")
        assert tuple(image.shape) == (1, 3, 224, 448), image.shape
        CALLS.append(dict(event="call", proprio=list(proprio.shape), **kw))
        g = torch.Generator(kw["rand_device"]).manual_seed(kw["seed"])
        return {"action": torch.rand(kw["action_horizon"], 7, generator=g) * 2 - 1}


class StandInFastWAMJoint(StandInFastWAM):
    """Fast-WAM-Joint's call shape: num_video_frames too."""

    def infer_action(self, *, prompt, input_image, action_horizon, proprio, negative_prompt,
                     text_cfg_scale, num_inference_steps, sigma_shift, seed, rand_device, tiled,
                     num_video_frames):
        return self._call(locals())


def _create(joint, **kwargs):
    CALLS.append(dict(event="build", joint=joint, **{k: (str(v) if k == "model_dtype" else v)
                                                     for k, v in kwargs.items()
                                                     if k != "video_dit_config"}))
    return StandInFastWAMJoint() if joint else StandInFastWAM()


def create_fastwam(**kwargs):
    return _create(False, **kwargs)


def create_fastwam_joint(**kwargs):
    return _create(True, **kwargs)
