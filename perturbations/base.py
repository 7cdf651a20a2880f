"""The perturbation contract: a base class whose hooks are all no-ops.

A perturbation is built from user parameters (``level=3``, ``kind="fog"``), checked in the
constructor. ``sample(rng)`` turns them into *realised* parameters: plain JSON data, a pure function
of the user parameters and the generator, so the same episode spec gives the same scene on any
machine and for any policy. The hooks then apply those realised parameters; they receive the env
wrapper (``bench.env.LiberoEnv``) and must only edit MuJoCo model/data arrays through it, which the
env restores before every reset, so nothing leaks from one episode into the next.

Order in which ``LiberoEnv`` calls the hooks on each reset:
    instruction -> before_reset -> (robosuite soft reset) -> init_state -> (set init state)
    -> after_reset
and on every rendered frame: observation.

Only a perturbation with ``rebuilds_scene`` (adding objects) changes the model itself: the worker
calls its ``scene(base_bddl, realised)`` right after ``sample`` and builds (or reuses, keyed by
path) the BDDL file it returns instead of the task's; ``scene`` may add what it decided from the
base file (the added objects) to ``realised``. Its ``init_state`` maps the task's init state onto
the rebuilt scene's longer state vector.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from bench.core.errors import BenchError


class Perturbation:
    name: ClassVar[str] = "none"
    dimension: ClassVar[str] = "clean"
    #: valid user parameter names and their types; unknown keys are refused with this list
    params_schema: ClassVar[dict[str, type]] = {}
    #: True only where the scene must be rebuilt (adding objects); an instance may set its own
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

    def scene(self, base_bddl: str, realised: dict) -> str | None:
        """The BDDL file to build instead of ``base_bddl`` (None: the base scene). Only called
        when ``rebuilds_scene``; must be a pure function of its arguments."""
        return None

    def init_state(self, env, state: np.ndarray, realised: dict) -> np.ndarray:
        """The flattened MuJoCo state to set for the task's init state ``state`` (after
        robosuite's reset, before ``after_reset``); a rebuilt scene maps it onto its own joints."""
        return state

    def before_reset(self, env, realised: dict) -> None:
        """Runs before robosuite's reset (e.g. initial joint targets)."""

    def after_reset(self, env, realised: dict) -> None:
        """Runs after the init state is set: edit model/data arrays here."""

    def observation(self, images: dict, realised: dict, rng: np.random.Generator) -> dict:
        """Return new images (never mutate the inputs). Keys: 'agentview', 'wrist'."""
        return images
