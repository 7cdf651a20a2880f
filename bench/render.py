"""Explicit headless OpenGL selection: EGL, then OSMesa, unless MUJOCO_GL is set.

Nothing happens at import time. ``setup_gl()`` must run before mujoco is imported in a process;
the parent calls it once and spawned workers inherit the choice through the environment.
"""

from __future__ import annotations

import os
import subprocess
import sys

from bench.errors import DependencyNotInstalled

_PROBE = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"
_BACKENDS = ("egl", "osmesa")
HINT = (
    "No headless OpenGL found (tried EGL and OSMesa). Install the Debian packages "
    "'libegl1 libgl1-mesa-dri' (EGL) or 'libosmesa6' (OSMesa), or set MUJOCO_GL."
)


def _probe(backend: str) -> bool:
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, timeout=60
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return proc.returncode == 0


def setup_gl() -> str:
    """Choose the GL backend for this process and its children; return its name."""
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen if chosen != "glfw" else "")
        return chosen
    for backend in _BACKENDS:
        if _probe(backend):
            os.environ["MUJOCO_GL"] = backend
            os.environ["PYOPENGL_PLATFORM"] = backend
            return backend
    raise DependencyNotInstalled(HINT)
