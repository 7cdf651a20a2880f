"""Built-in policies that need no weights: baselines and plumbing checks."""

from __future__ import annotations

import zlib

import numpy as np

from policies.base import EpisodeInfo, Policy

NOOP = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)


def _check_chunk(chunk) -> None:
    if int(chunk) < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")


class NoopPolicy(Policy):
    """Holds still with the gripper open (the no-op action)."""

    name = "noop"
    needs_images = False

    def __init__(self, chunk: int = 5):
        super().__init__(chunk=int(chunk))
        self.check_config({"chunk": chunk})
        self.chunk = int(chunk)

    @classmethod
    def check_config(cls, config: dict) -> None:
        _check_chunk(config.get("chunk", 5))

    def act(self, obs):
        return np.tile(NOOP, (self.chunk, 1))


class RandomPolicy(Policy):
    """Uniform random actions in [-scale, scale], gripper +-1; seeded per episode from its seed."""

    name = "random"

    def __init__(self, scale: float = 1.0, chunk: int = 5, seed_offset: int = 0):
        super().__init__(scale=float(scale), chunk=int(chunk), seed_offset=int(seed_offset))
        RandomPolicy.check_config({"scale": scale, "chunk": chunk})
        self.scale, self.chunk, self.seed_offset = float(scale), int(chunk), int(seed_offset)
        self._rng = np.random.default_rng(0)

    @classmethod
    def check_config(cls, config: dict) -> None:
        scale = config.get("scale", 1.0)
        if not 0 < float(scale) <= 1:
            raise ValueError(f"scale must be in (0, 1], got {scale}")
        _check_chunk(config.get("chunk", 5))

    def reset(self, episode: EpisodeInfo) -> None:
        # the suite too (task 3 of libero_goal and of libero_10 are different tasks); a
        # perturbed episode draws the same actions as its clean twin (common random numbers)
        ss = np.random.SeedSequence([episode.seed + self.seed_offset,
                                     zlib.crc32(episode.task_suite.encode()), episode.task_id,
                                     episode.init_state])
        self._rng = np.random.default_rng(ss)

    def act(self, obs):
        # Reads both images so it is a fair stand-in for a vision policy (renders are not skipped).
        _ = int(obs["agentview_image"][0, 0, 0]) + int(obs["wrist_image"][0, 0, 0])
        a = self._rng.uniform(-self.scale, self.scale, size=(self.chunk, 7))
        a[:, 6] = np.where(self._rng.random(self.chunk) < 0.5, -1.0, 1.0)
        return a
