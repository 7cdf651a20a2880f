"""Stand-in for ``dreamwam.runtime`` (build_model, load_model_checkpoint)."""

import torch

from dreamwam import CALLS


class StandInDreamWAM(torch.nn.Module):
    def __init__(self, setting):
        super().__init__()
        self.setting = setting

    def sample_action(self, *, first_frame_latents, context, context_mask, proprio, action_horizon,
                      num_video_latent_frames, num_steps=10, seed=None, rand_device="cpu"):
        assert tuple(first_frame_latents.shape) == (1, 48, 1, 14, 28)
        CALLS.append(dict(setting=self.setting, proprio_dtype=str(proprio.dtype),
                          proprio_shape=list(proprio.shape), action_horizon=action_horizon,
                          num_video_latent_frames=num_video_latent_frames, num_steps=num_steps,
                          seed=seed, rand_device=rand_device, context=list(context.shape)))
        g = torch.Generator(rand_device).manual_seed(seed)
        return torch.rand(1, action_horizon, 7, generator=g) * 2 - 1


def build_model(config, device, dtype):
    CALLS.append(dict(event="build", setting=config.setting, name=config.name, dtype=str(dtype)))
    return StandInDreamWAM(config.setting)


def load_model_checkpoint(model, path, strict=True):
    CALLS.append(dict(event="load", path=str(path), strict=strict))
