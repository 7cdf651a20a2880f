"""Gymnasium environments over the harness's scenes: one registered id,
``libero_bench/LIBERO-v0`` (``bench.envs.libero.LiberoGymEnv``), and ``Perturb``, a wrapper that
adds the harness's perturbation transforms to it. docs/gym.md has the details.

Importing this package is cheap (the env module, which loads LIBERO and MuJoCo, is imported
when an env is made); ``import bench`` registers the id with gymnasium.
"""

from __future__ import annotations

ENV_ID = "libero_bench/LIBERO-v0"
ENTRY_POINT = "bench.envs.libero:LiberoGymEnv"

__all__ = ["ENTRY_POINT", "ENV_ID", "EnvArgumentError", "LiberoGymEnv", "Perturb", "episode_spec",
           "register"]

_LAZY = {"LiberoGymEnv": "bench.envs.libero", "EnvArgumentError": "bench.envs.libero",
         "episode_spec": "bench.envs.libero",
         "Perturb": "bench.envs.wrappers"}


def register() -> bool:
    """Register ``ENV_ID`` with gymnasium (a lazy entry point: nothing heavy is imported);
    False where gymnasium is not installed. Registering twice is a no-op."""
    try:
        import gymnasium
    except ImportError:
        return False
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT, nondeterministic=False)
    return True


class _RegisterWhenImported:
    """A one-shot import hook: ``register()`` right after gymnasium itself is first imported.

    ``import bench`` must not pay gymnasium's import (~0.2 s, numpy included) in every CLI
    process, yet ``import bench; import gymnasium; gymnasium.make(ENV_ID)`` must work in either
    import order: where gymnasium is already loaded, ``register_on_import`` registers at once.
    """

    def find_spec(self, name, path=None, target=None):
        if name != "gymnasium":
            return None
        import importlib.util
        import sys

        sys.meta_path.remove(self)  # find the real spec, once
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        run = spec.loader.exec_module

        def exec_module(module):
            run(module)
            register()

        spec.loader.exec_module = exec_module
        return spec


def register_on_import() -> None:
    import sys

    if "gymnasium" in sys.modules:
        register()
    elif not any(isinstance(f, _RegisterWhenImported) for f in sys.meta_path):
        sys.meta_path.insert(0, _RegisterWhenImported())


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'bench.envs' has no attribute {name!r}")
