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


def setup_gl(slot: int | None = None) -> str:
    """Choose the GL backend for this process and its children; return its name. ``slot``: the
    worker number, in a worker (see ``_egl_device``)."""
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen if chosen != "glfw" else "")
        _egl_device(chosen, slot)
        return chosen
    for backend in _BACKENDS:
        if _probe(backend):
            os.environ["MUJOCO_GL"] = backend
            os.environ["PYOPENGL_PLATFORM"] = backend
            _egl_device(backend, slot)
            return backend
    raise DependencyNotInstalled(HINT)


NVIDIA_PROC = "/proc/driver/nvidia/gpus"


def gpu_ids(environ=None, proc: str | None = None) -> list[str]:
    """The GPUs this process may use, as CUDA_VISIBLE_DEVICES entries: that variable's where it
    is set (empty: none), else one per GPU the NVIDIA driver lists. [] on a machine without."""
    environ = os.environ if environ is None else environ
    cvd = environ.get("CUDA_VISIBLE_DEVICES")
    if cvd is not None:
        ids = [d.strip() for d in cvd.split(",") if d.strip()]
        return [] if not ids or ids[0].startswith("-") else ids
    try:
        return [str(i) for i in range(len(os.listdir(proc or NVIDIA_PROC)))]
    except OSError:
        return []


def spread_gpus(pool: list[str], environ=None, device: str = "") -> tuple[list[str], str]:
    """The GPUs that local workers are spread over (worker i sees one GPU, as both its CUDA
    device 0 and its EGL device), and why not where they are not: [] with a reason."""
    environ = os.environ if environ is None else environ
    if len(pool) < 2:
        return [], ""
    if environ.get("MUJOCO_EGL_DEVICE_ID"):
        return [], "MUJOCO_EGL_DEVICE_ID is set"
    if ":" in (device or ""):
        return [], f"--device {device} names one GPU"
    if not all(d.isdigit() for d in pool):
        return [], "CUDA_VISIBLE_DEVICES names GPUs by UUID, not by index"
    return pool, ""


def least_loaded(pool: list[str], taken: list[str]) -> str:
    """The GPU of ``pool`` that the fewest live workers use (the first of the ties)."""
    return min(pool, key=lambda g: (taken.count(g), pool.index(g)))


def _egl_device(backend: str, slot: int | None = None) -> None:
    """robosuite picks its EGL device from CUDA_VISIBLE_DEVICES and fails on an empty one
    (``int('')``): the value Ray gives every actor that holds no GPU on a GPU node, and a
    common way to hide GPUs from torch. Rendering then does not depend on CUDA: name EGL
    device 0 (the first GPU, or Mesa's software device) instead, which leaves torch's view of
    the GPUs as it was. Worker ``slot`` of several takes device slot mod (the node's GPUs), so
    a node's Ray env actors do not all render on its first GPU. An explicit
    MUJOCO_EGL_DEVICE_ID wins."""
    if backend == "egl" and os.environ.get("CUDA_VISIBLE_DEVICES") == "" \
            and not os.environ.get("MUJOCO_EGL_DEVICE_ID"):
        n = len(gpu_ids({}))
        os.environ["MUJOCO_EGL_DEVICE_ID"] = str(slot % n if slot is not None and n else 0)


_GL_INFO: list = []


def gl_info() -> str | None:
    """The OpenGL implementation this process renders with, "vendor | renderer | version", read
    from a context made the way robosuite makes its own (its GLContext, the default device).

    MUJOCO_GL names only the window-system layer: EGL on llvmpipe and EGL on an NVIDIA driver, or
    two Mesa builds, rasterize differently, so a policy sees other pixels. None when no context
    can be made here (the run itself then fails at its first render with the real error)."""
    if not _GL_INFO:
        _GL_INFO.append(_read_gl_info())
    return _GL_INFO[0]


def _read_gl_info() -> str | None:
    import logging

    # robosuite's import warns of its missing private macro file; in `bench run`'s own process
    # (which renders nothing else) that would be noise in front of a one-line error
    log = logging.getLogger("robosuite_logs")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        from OpenGL import GL
        from robosuite.utils.binding_utils import GLContext

        log.setLevel(level)
        ctx = GLContext(max_width=8, max_height=8, device_id=-1)
        try:
            ctx.make_current()
            parts = [GL.glGetString(k) for k in (GL.GL_VENDOR, GL.GL_RENDERER, GL.GL_VERSION)]
        finally:
            ctx.free()
    except Exception:  # noqa: BLE001 - any failure means "cannot tell", never a crash here
        return None
    finally:
        log.setLevel(level)
    return " | ".join(p.decode(errors="replace") if isinstance(p, bytes) else str(p)
                      for p in parts)
