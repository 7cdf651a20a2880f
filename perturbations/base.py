"""The perturbation contract: a base class whose hooks are all no-ops.

A perturbation is built from user parameters (``level=3``, ``kind="fog"``), checked in the
constructor. ``sample(rng)`` turns them into *realised* parameters: plain JSON data, a pure function
of the user parameters and the generator, so the same episode spec gives the same scene on any
machine and for any policy. The hooks then apply those realised parameters; they receive the env
wrapper (``bench.env.LiberoEnv``) and must only edit MuJoCo model/data arrays through it, which the
env restores before every reset, so nothing leaks from one episode into the next.

Order in which ``LiberoEnv`` calls the hooks on each reset:
    instruction -> before_reset -> (robosuite soft reset, init state) -> after_reset
and on every rendered frame: observation.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from bench.errors import BenchError


class Perturbation:
    name: ClassVar[str] = "none"
    dimension: ClassVar[str] = "clean"
    #: valid user parameter names and their types; unknown keys are refused with this list
    params_schema: ClassVar[dict[str, type]] = {}
    #: True only where the scene must be rebuilt (adding objects)
    rebuilds_scene: ClassVar[bool] = False
    #: True when physics is untouched (camera, light, background, noise, robot appearance)
    visual_only: ClassVar[bool] = False

    def __init__(self, **params: Any):
        bad = sorted(set(params) - set(self.params_schema))
        if bad:
            raise BenchError(
                f"Unknown key(s) {', '.join(bad)} for perturbation {self.name!r}. "
                f"Valid keys: {', '.join(sorted(self.params_schema)) or '(none)'}"
            )
        self.params = dict(params)

    def sample(self, rng: np.random.Generator) -> dict:
        """Realised parameters for one episode (JSON-able). Pure: no env access."""
        return dict(self.params)

    def level(self, realised: dict) -> int | None:
        return realised.get("level")

    def instruction(self, text: str, realised: dict) -> str:
        return text

    def before_reset(self, env, realised: dict) -> None:
        """Runs before robosuite's reset (e.g. initial joint targets)."""

    def after_reset(self, env, realised: dict) -> None:
        """Runs after the init state is set: edit model/data arrays here."""

    def observation(self, images: dict, realised: dict, rng: np.random.Generator) -> dict:
        """Return new images (never mutate the inputs). Keys: 'agentview', 'wrist'."""
        return images
