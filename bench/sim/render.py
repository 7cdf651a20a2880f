"""Explicit headless OpenGL selection: EGL, then OSMesa, unless MUJOCO_GL is set.

Nothing happens at import time. ``setup_gl()`` must run before mujoco is imported in a process;
the parent calls it once and spawned workers inherit the choice through the environment.
"""

from __future__ import annotations

import os
import subprocess
import sys

from bench.core.errors import DependencyNotInstalled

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


def setup_gl(claim_gpu: bool = False) -> str:
    """Choose the GL backend for this process and its children; return its name.
    ``claim_gpu``: this process is a worker that may claim one of the node's GPUs to render on
    (see ``_egl_device``)."""
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen if chosen != "glfw" else "")
        _egl_device(chosen, claim_gpu)
        return chosen
    for backend in _BACKENDS:
        if _probe(backend):
            os.environ["MUJOCO_GL"] = backend
            os.environ["PYOPENGL_PLATFORM"] = backend
            _egl_device(backend, claim_gpu)
            return backend
    raise DependencyNotInstalled(HINT)


NVIDIA_PROC = "/proc/driver/nvidia/gpus"
# prints one character per EGL device: "n" where it is an NVIDIA GPU (EGL_NV_device_cuda)
_EGL_PROBE = (
    "import ctypes\n"
    "from mujoco.egl import egl_ext as E\n"
    "from OpenGL import EGL\n"
    "q = ctypes.CFUNCTYPE(ctypes.c_char_p, EGL.EGLDeviceEXT, EGL.EGLint)("
    "EGL.eglGetProcAddress('eglQueryDeviceStringEXT'))\n"
    "print(''.join('n' if b'EGL_NV_device_cuda' in (q(d, EGL.EGL_EXTENSIONS) or b'') else '-'"
    " for d in E.eglQueryDevicesEXT()))\n")


def gpu_ids(environ=None, proc: str | None = None) -> list[str]:
    """The GPUs this process may use, as CUDA_VISIBLE_DEVICES entries: that variable's where it
    is set (empty: none; CUDA ignores the entries from an invalid one such as -1 on), else one
    per GPU the NVIDIA driver lists. [] on a machine without."""
    environ = os.environ if environ is None else environ
    cvd = environ.get("CUDA_VISIBLE_DEVICES")
    if cvd is not None:
        ids = [d.strip() for d in cvd.split(",") if d.strip()]
        cut = next((i for i, d in enumerate(ids) if d.startswith("-")), len(ids))
        return ids[:cut]
    try:
        return [str(i) for i in range(len(os.listdir(proc or NVIDIA_PROC)))]
    except OSError:
        return []


def gpu_models(proc: str | None = None) -> list[str]:
    """The model of each GPU the NVIDIA driver lists (bus order), from its information file."""
    proc = proc or NVIDIA_PROC
    out = []
    try:
        buses = sorted(os.listdir(proc))
    except OSError:
        return []
    for bus in buses:
        try:
            with open(os.path.join(proc, bus, "information")) as f:
                out.append(next((ln.split(":", 1)[1].strip() for ln in f
                                 if ln.startswith("Model:")), "?"))
        except OSError:
            out.append("?")
    return out


def egl_devices() -> str | None:
    """One character per EGL device ("n": an NVIDIA GPU, "-": another, such as Mesa's software
    device), asked of a fresh process; None when EGL cannot be asked."""
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    try:
        p = subprocess.run([sys.executable, "-c", _EGL_PROBE], env=env, capture_output=True,
                           text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    lines = p.stdout.strip().splitlines()  # the last line: a library may print before it
    return lines[-1].strip() if p.returncode == 0 and lines else None


def spread_gpus(pool: list[str], environ=None, device: str = "", models: list[str] = (),
                egl: str | None = None, backend: str = "egl") -> tuple[list[str], str]:
    """The GPUs that local workers are spread over (worker i sees one GPU, as both its CUDA
    device 0 and, under EGL, the device robosuite renders on: EGL device int(that id)), and
    why not where they are not: [] with a reason. ``models``: the driver's GPU models;
    ``egl``: ``egl_devices()``."""
    environ = os.environ if environ is None else environ
    if len(pool) < 2:
        return [], ""
    if environ.get("MUJOCO_EGL_DEVICE_ID"):
        return [], "MUJOCO_EGL_DEVICE_ID is set"
    if ":" in (device or ""):
        return [], f"--device {device} names one GPU"
    if not all(d.isdigit() for d in pool):
        return [], "CUDA_VISIBLE_DEVICES names GPUs by UUID or MIG id, not by index"
    if len(set(models)) > 1:
        # each renders differently: a run's rows must come from one renderer
        return [], f"the GPUs are of different models ({', '.join(sorted(set(models)))})"
    if backend == "egl":
        if egl is None:
            return [], "EGL could not be asked which devices it renders on"
        if any(int(g) >= len(egl) or egl[int(g)] != "n" for g in pool):
            return [], (f"EGL renders on {egl.count('n')} NVIDIA GPU(s) of its {len(egl)} "
                        "device(s), not on each of these (no NVIDIA EGL library, as in a "
                        "container without the graphics capability?)")
    return pool, ""


def local_gpu_split(backend: str, device: str = "") -> tuple[list[str], str]:
    """``spread_gpus`` for this machine (the EGL probe runs only where there are 2+ GPUs)."""
    pool = gpu_ids()
    if len(pool) < 2:
        return [], ""
    return spread_gpus(pool, device=device, models=gpu_models(),
                       egl=egl_devices() if backend == "egl" else None, backend=backend)


def least_loaded(pool: list[str], taken: list[str]) -> str:
    """The GPU of ``pool`` that the fewest live workers use (the first of the ties)."""
    return min(pool, key=lambda g: (taken.count(g), pool.index(g)))


_CLAIM: list = []  # the open file of this process's claim on an EGL device


def claim_device(candidates: list[int], where: str | None = None) -> int:
    """The device of ``candidates`` that the fewest live processes of this node have claimed
    (the first of the ties). A claim is a lock on a file in the node's temp dir, freed when its
    process ends, so Ray env actors of one node, started in any order and replaced at any time,
    share its GPUs; counting and claiming happen under one node-wide lock. Where the temp dir
    takes no locks (some network file systems), device ``candidates[0]``."""
    import fcntl
    import tempfile

    d = where or os.path.join(tempfile.gettempdir(), f"bench-egl-{os.getuid()}")
    fds = []

    def try_lock(path: str):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        fds.append(fd)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return None
        return fd

    try:
        os.makedirs(d, exist_ok=True)
        guard = os.open(os.path.join(d, "claims.lock"), os.O_RDWR | os.O_CREAT, 0o644)
        fds.append(guard)
        fcntl.flock(guard, fcntl.LOCK_EX)
        held: dict[int, int] = {}
        free: dict[int, str] = {}
        for i in candidates:
            held[i] = 0
            for rank in range(4096):
                path = os.path.join(d, f"device{i}.{rank}")
                if not os.path.exists(path):
                    free.setdefault(i, path)
                    break
                fd = try_lock(path)
                if fd is None:
                    held[i] += 1
                else:  # a claim whose process ended: free again
                    fcntl.flock(fd, fcntl.LOCK_UN)
                    free.setdefault(i, path)
        best = min((i for i in candidates if i in free), key=lambda i: (held[i],
                                                                        candidates.index(i)))
        fd = try_lock(free[best])
        if fd is None:
            return candidates[0]
        fds.remove(fd)
        _CLAIM.append(fd)
        return best
    except (OSError, ValueError):  # no locks here, no space, read-only: no claim
        return candidates[0]
    finally:
        for fd in fds:
            os.close(fd)  # the guard's lock ends with it


def _egl_device(backend: str, claim_gpu: bool = False) -> None:
    """robosuite picks its EGL device from CUDA_VISIBLE_DEVICES and fails on an empty one
    (``int('')``): the value Ray gives every actor that holds no GPU on a GPU node, and a
    common way to hide GPUs from torch. Rendering then does not depend on CUDA: name EGL
    device 0 (the first GPU, or Mesa's software device) instead, which leaves torch's view of
    the GPUs as it was. A worker (``claim_gpu``) on a node whose EGL renders on several NVIDIA
    GPUs of one model claims the least used of them instead, so a node's Ray env actors do not
    all render on its first GPU. An explicit MUJOCO_EGL_DEVICE_ID wins."""
    if backend == "egl" and os.environ.get("CUDA_VISIBLE_DEVICES") == "" \
            and not os.environ.get("MUJOCO_EGL_DEVICE_ID"):
        dev = 0
        if claim_gpu and len(gpu_ids({})) >= 2 and len(set(gpu_models())) == 1:
            egl = egl_devices() or ""
            nvidia = [i for i, c in enumerate(egl) if c == "n"]
            if len(nvidia) >= 2:
                dev = claim_device(nvidia)
        os.environ["MUJOCO_EGL_DEVICE_ID"] = str(dev)


def unpin_import_frames() -> None:
    """PyOpenGL 4 keeps the ImportError of its optional C layer (``OpenGL_accelerate``, not
    installed) in ``OpenGL._dispatch._IMPORT_ERROR``. Its traceback's frames reach back through
    every caller of the first OpenGL import, with their locals: where that was a LiberoEnv's
    ``__init__`` (a process whose first scene came before any ``gl_info()``), the scene (model,
    data, controller, ~300 MB) stayed alive for good after it was closed. The error's message is
    all PyOpenGL reads of it. Call after any code that may have imported OpenGL first."""
    err = getattr(sys.modules.get("OpenGL._dispatch"), "_IMPORT_ERROR", None)
    if isinstance(err, BaseException):
        err.__traceback__ = None


_GL_INFO: list = []


def gl_info() -> str | None:
    """The OpenGL implementation this process renders with, "vendor | renderer | version", read
    from a context made the way robosuite makes its own (its GLContext, the default device).

    MUJOCO_GL names only the window-system layer: EGL on llvmpipe and EGL on an NVIDIA driver, or
    two Mesa builds, rasterize differently, so a policy sees other pixels. None when no context
    can be made here (the run itself then fails at its first render with the real error)."""
    if not _GL_INFO:
        _GL_INFO.append(_read_gl_info())
        unpin_import_frames()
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
