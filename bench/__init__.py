"""LIBERO / LIBERO-Plus benchmark harness.

Importing this package is cheap: it never imports torch, mujoco or LIBERO. Those load inside the
worker that needs them (see ``bench.sim.render`` and ``bench.sim.env``). It registers the
gymnasium env ``libero_bench/LIBERO-v0`` (a lazy entry point; docs/gym.md), and ``evaluate``
(``bench.api.evaluate``: a live policy in this process; docs/evaluate.md) loads on first use.
"""

from bench.core.provenance import __version__
from bench.envs import ENV_ID, register_on_import as _register_envs

__all__ = ["ENV_ID", "__version__", "evaluate"]

_register_envs()


def __getattr__(name: str):
    if name == "evaluate":
        from bench.api import evaluate

        return evaluate
    raise AttributeError(f"module 'bench' has no attribute {name!r}")
