"""LIBERO / LIBERO-Plus benchmark harness.

Importing this package is cheap: it never imports torch, mujoco or LIBERO. Those load inside the
worker that needs them (see ``bench.sim.render`` and ``bench.sim.env``).
"""

from bench.core.provenance import __version__

__all__ = ["__version__"]
