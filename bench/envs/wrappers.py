"""``Perturb``: the harness's seven perturbation transforms as one gymnasium wrapper.

``Perturb(env, "camera:level=3", "noise:level=2")`` plays the episodes that
``gymnasium.make("libero_bench/LIBERO-v0", ..., perturb=["camera:level=3", "noise:level=2"])``
plays: the same EpisodeSpec as ``bench run --perturb camera:level=3 --perturb noise:level=2``,
so the same realised draws, scene and frames. It does not transform observations itself: it
sets the perturbations of the env it wraps, which applies them in the scene (a camera pose, a
light, textures, the robot's start, added objects) and to the frames (noise), as a worker does.

Non-obvious behaviours:
- The wrapped env (``env.unwrapped``, a ``LiberoGymEnv``) is changed: its episodes carry the
  perturbations from the next reset on, and an episode under way ends (reset next).
- Wrappers stack: ``Perturb(Perturb(env, "camera:level=3"), "noise:level=2")`` is the two-spec
  call (the order is ``--perturb``'s). One name twice is refused, as by ``bench run``.
- A LIBERO-Plus variant's env is refused: its variant carries its own perturbations.
"""

from __future__ import annotations

import gymnasium

from bench.envs.libero import EnvArgumentError, LiberoGymEnv


class Perturb(gymnasium.Wrapper):
    """Add perturbation transforms (``"name:key=value,..."`` strings or ``(name, params)``
    pairs; docs/perturbations.md lists them) to a ``libero_bench/LIBERO-v0`` env."""

    def __init__(self, env: gymnasium.Env, *specs):
        base = getattr(env, "unwrapped", None)
        if not isinstance(base, LiberoGymEnv):
            raise EnvArgumentError("Perturb requires a libero_bench/LIBERO-v0 env (gymnasium.make"
                                   "('libero_bench/LIBERO-v0', ...)), got "
                                   f"{type(base if base is not None else env).__name__}")
        if len(specs) == 1 and isinstance(specs[0], list):
            specs = tuple(specs[0])
        super().__init__(env)
        base.add_perturbations(list(specs))
        self.specs = tuple(specs)
