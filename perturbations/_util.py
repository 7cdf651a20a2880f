"""Small helpers shared by the perturbation modules: parameter checks, quaternions, names.

Quaternions are MuJoCo's (w, x, y, z) throughout. Angles in degrees at the interfaces.
"""

from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np

from bench.core.errors import BenchError

LEVELS = (1, 2, 3, 4, 5)
DEFAULT_LEVEL = 3


def fail(p, msg: str) -> None:
    """Raise the one-line error every perturbation uses for a bad value."""
    raise BenchError(f"{p.name}: {msg}. Valid keys: {', '.join(sorted(p.params_schema))}")


def get_level(p, params: dict, default: int | None = DEFAULT_LEVEL) -> int | None:
    v = params.get("level", default)
    if v is None:
        return None
    try:
        ok = not isinstance(v, bool) and float(v) in LEVELS
    except (TypeError, ValueError):
        ok = False
    if not ok:
        fail(p, f"level must be one of 1-5, got {v!r}")
    return int(float(v))


def get_float(p, params: dict, key: str, lo: float = -math.inf, hi: float = math.inf,
              default: float | None = None) -> float | None:
    if key not in params or params[key] is None:
        return default
    v = params[key]
    try:
        if isinstance(v, bool):
            raise ValueError
        f = float(v)
    except (TypeError, ValueError):
        fail(p, f"{key} must be a number, got {v!r}")
    if not (lo <= f <= hi) or not math.isfinite(f):
        fail(p, f"{key} must be in [{lo:g}, {hi:g}], got {v!r}")
    return f


def get_int(p, params: dict, key: str, lo: int, hi: int, default: int | None = None) -> int | None:
    f = get_float(p, params, key, lo, hi)
    if f is None:
        return default
    if f != int(f):
        fail(p, f"{key} must be an integer in [{lo}, {hi}], got {params[key]!r}")
    return int(f)


def get_bool(p, params: dict, key: str, default: bool = False) -> bool:
    v = params.get(key, default)
    if isinstance(v, bool):
        return v
    if isinstance(v, (int, float)) and v in (0, 1):
        return bool(v)
    if isinstance(v, str) and v.lower() in ("true", "false", "yes", "no", "on", "off", "1", "0"):
        return v.lower() in ("true", "yes", "on", "1")
    fail(p, f"{key} must be true or false, got {v!r}")


def get_choice(p, params: dict, key: str, choices: Iterable[str], default: str | None = None):
    v = params.get(key, default)
    choices = tuple(choices)
    if v is not None and v not in choices:
        fail(p, f"{key} must be one of {', '.join(choices)}, got {v!r}")
    return v


def number_list(p, key: str, v: Any, n: int | None = None) -> list[float]:
    """A list from a list/tuple or a string "a/b/c" (commas separate CLI keys, so not commas)."""
    if isinstance(v, str):
        parts = [s for s in v.replace(":", "/").replace(";", "/").replace(" ", "/")
                 .replace("_", "/").split("/") if s]
    elif isinstance(v, (list, tuple, np.ndarray)):
        parts = list(v)
    else:
        parts = [v]
    try:
        out = [float(x) for x in parts]
    except (TypeError, ValueError):
        fail(p, f"{key} must be numbers separated by '/', got {v!r}")
    if n is not None and len(out) != n:
        fail(p, f"{key} needs {n} numbers separated by '/', got {v!r}")
    if not all(math.isfinite(x) for x in out):
        fail(p, f"{key} must be finite, got {v!r}")
    return out


def band(rng: np.random.Generator, level: int, step: float, signed: bool = True) -> float:
    """A magnitude in [step*(level-1), step*level) with a random sign: disjoint bands per level,
    so a higher level is always a larger change of this parameter."""
    mag = step * (level - 1 + rng.uniform(0.25, 1.0))
    return float(mag * (rng.choice((-1.0, 1.0)) if signed else 1.0))


def r4(x) -> float:
    return round(float(x), 4)


# --- quaternions (w, x, y, z) ---------------------------------------------------------------
def qmul(a, b) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def qaxis(axis, deg: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    h = math.radians(deg) / 2
    return np.concatenate([[math.cos(h)], math.sin(h) * axis])


def qnorm(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q)


def qrot(q, v) -> np.ndarray:
    """Rotate vector v by unit quaternion q."""
    q = qnorm(q)
    w, u = q[0], q[1:]
    v = np.asarray(v, dtype=np.float64)
    return v + 2 * w * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))


def qmat(q) -> np.ndarray:
    """3x3 rotation matrix; its columns are the frame's x, y, z axes in world coordinates."""
    return np.stack([qrot(q, e) for e in np.eye(3)], axis=1)


def name_of(model, objtype: str, i: int) -> str:
    import mujoco

    return mujoco.mj_id2name(model, getattr(mujoco.mjtObj, f"mjOBJ_{objtype.upper()}"), i) or ""


def obj_id(model, objtype: str, name: str) -> int:
    import mujoco

    return mujoco.mj_name2id(model, getattr(mujoco.mjtObj, f"mjOBJ_{objtype.upper()}"), name)
