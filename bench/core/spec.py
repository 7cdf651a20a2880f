"""Episode specs: plain data from which everything downstream follows.

``episode_key`` hashes what identifies an episode (suite, task, dimension, variant, init state,
seed, the instruction, the perturbations that realise the variant and their fidelity, policy name
and config); ``scene_key`` hashes the same minus the policy, so two policies' rows can be paired
on identical scenes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_default)


def _default(o):
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def short_hash(obj: Any, n: int = 16) -> str:
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()[:n]


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    suite: str
    task_suite: str
    task_id: int
    task_name: str
    bddl_file: str
    init_states_file: str
    init_state: int
    instruction: str
    seed: int
    policy: str
    policy_config: dict
    max_steps: int
    wait_steps: int
    replan_steps: int
    image_size: int = 256
    dimension: str = "clean"
    #: user-level description of the variant (perturbation specs or an official variant's data)
    variant: dict = dataclasses.field(default_factory=dict)
    #: ((name, params), ...) perturbations to build in the worker
    perturbations: tuple = ()
    level: int | None = None
    fidelity: str = "exact"
    difficulty: int | None = None
    flags: str = ""
    #: the scene a worker builds and reuses; defaults to the task's BDDL file
    scene_file: str = ""

    def identity(self, with_policy: bool = True) -> dict:
        """What makes the episode this one (its key, and without the policy its scene_key). The
        step limit, wait and replan steps and image size are not in it: they are the run's
        config, which a resume compares whole and the report splits labels by, so
        ``scene_key`` pairs one scene across policies run under different protocols."""
        d = {"suite": self.suite, "task_suite": self.task_suite, "task_id": self.task_id,
             "dimension": self.dimension, "variant": self.variant, "init_state": self.init_state,
             "seed": self.seed,
             # what the scene and the policy's input are made of: an official variant's name
             # alone does not say whether it ran upstream's scene or a substitute transform,
             # at which level, or with which prompt (since 0.3)
             "instruction": self.instruction, "perturbations": self.perturbations,
             "fidelity": self.fidelity}
        if with_policy:
            d.update(policy=self.policy, policy_config=self.policy_config)
        return d

    @property
    def episode_key(self) -> str:
        return short_hash(self.identity())

    @property
    def scene_key(self) -> str:
        return short_hash(self.identity(with_policy=False))

    @property
    def draw_key(self) -> str:
        """What seeds the scene's random draws (image noise, a transform's sampled values): the
        episode's place in the plan, not its prompt or the transforms' level, so the same
        variant with another prompt source or level draws the same (common random numbers)."""
        d = self.identity(with_policy=False)
        for k in ("instruction", "perturbations", "fidelity"):
            del d[k]
        return short_hash(d)

    @property
    def scene(self) -> str:
        return self.scene_file or self.bddl_file

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "EpisodeSpec":
        d = dict(d)
        d["perturbations"] = tuple(tuple(p) for p in d.get("perturbations", ()))
        return cls(**d)
