"""Stand-ins for ``dreamwam.components`` (the Wan2.2 VAE and the UMT5 context encoder)."""

import torch

from dreamwam import CALLS


class _VAE:
    def single_encode(self, x, device):
        assert tuple(x.shape) == (1, 3, 1, 224, 448) and float(x.abs().max()) <= 1
        CALLS.append(dict(event="vae", dtype=str(x.dtype)))
        return torch.zeros(1, 48, 1, 14, 28, dtype=x.dtype)


def load_wan_vae(path, device, dtype):
    return _VAE()


class WanContextEncoder:
    def __init__(self, checkpoint, tokenizer, device, dtype, context_length=128):
        self.n = context_length

    def __call__(self, prompts):
        CALLS.append(dict(event="text", prompts=list(prompts)))
        return torch.zeros(len(prompts), self.n, 8), torch.ones(len(prompts), self.n)
