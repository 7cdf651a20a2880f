"""The policy contract, in the spirit of openpi-client's 13-line BasePolicy.

Observation passed to ``act`` (all numpy, upright images, see ``bench.env``):
    agentview_image, wrist_image : uint8 [H, W, 3]
    eef_pos [3] (m, world), eef_quat [4] (xyzw), gripper_qpos [2], joint_pos [7] (rad)
    instruction : str
``act`` returns an action chunk, float [k, 7]: OSC_POSE deltas in [-1, 1] and the gripper
(-1 open, +1 close). The episode loop executes the first ``replan_steps`` rows, then asks again.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import numpy as np


@dataclasses.dataclass(frozen=True)
class EpisodeInfo:
    """What a policy may know about the episode that starts (for seeding and logging)."""

    episode_key: str
    task_suite: str
    task_id: int
    instruction: str
    seed: int
    init_state: int


class Policy:
    name: ClassVar[str] = "policy"
    #: the named protocol (bench.suites.PROTOCOLS) this policy was trained and evaluated with
    protocol: ClassVar[str] = "openpi"
    #: the camera image size the policy wants from the env
    image_size: ClassVar[int] = 256
    #: False lets the loop skip rendering at queries (e.g. noop); images are then absent
    needs_images: ClassVar[bool] = True
    #: True when ``act_batch`` evaluates several observations in one call (its per-episode
    #: state is then keyed by ``obs["episode_key"]``: K episodes in lockstep share the instance)
    batched: ClassVar[bool] = False
    #: True when one instance may serve several episodes at once, their ``reset`` and ``act``
    #: calls interleaved, because all per-episode state is keyed by ``obs["episode_key"]``.
    #: ``--ray-policy-actors`` shares an instance among env actors only then (or when batched).
    shareable: ClassVar[bool] = False

    def __init__(self, **config: Any):
        self.config = dict(config)

    @classmethod
    def config_keys(cls) -> frozenset | None:
        """The --policy-arg keys this policy takes, for a check before any worker starts; None:
        read them from the constructor's signature (a constructor with ``**config`` then has
        the last word, in the worker)."""
        return None

    @classmethod
    def check_config(cls, config: dict) -> None:
        """Refuse bad values (ValueError) before any worker starts: cheap checks only, nothing
        loaded; the constructor, in the worker, has the last word."""

    def reset(self, episode: EpisodeInfo) -> None:
        """Called before each episode."""

    def act(self, obs: dict) -> np.ndarray:
        """One observation -> action chunk float [k, 7]."""
        raise NotImplementedError

    def act_batch(self, observations: list[dict]) -> list[np.ndarray]:
        return [self.act(o) for o in observations]

    def metadata(self) -> dict:
        """Plain data recorded in the manifest (name, protocol, image size, config, version)."""
        return {"name": self.name, "protocol": self.protocol, "image_size": self.image_size,
                "config": self.config}

    def close(self) -> None:
        """Release resources (sockets, GPU memory)."""
