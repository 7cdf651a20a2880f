"""LIBERO / LIBERO-Plus benchmark harness.

Importing this package is cheap: it never imports torch, mujoco or LIBERO. Those load inside the
worker that needs them (see ``bench.render`` and ``bench.env``).
"""

__version__ = "0.1.0"
