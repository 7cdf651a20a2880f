"""Camera: move the agentview camera (only it; the wrist camera never moves).

Two modes.

``harness`` (default): from the scene's own agentview pose, orbit about LIBERO-Plus's pivot
(0, 0, 0.8): ``elevation`` about the horizontal axis perpendicular to the view (positive = up),
then ``azimuth`` about the vertical axis (positive = counter-clockwise from above), then
``distance_scale`` along the pivot ray, then ``pan`` (about world vertical) and ``tilt`` (about
the camera's own x axis, positive = look up) in place, and an optional ``fovy``. Levels 1-5 draw
each magnitude from disjoint bands (azimuth 8 deg, elevation 3 deg, distance 5 %, pan/tilt 1 deg
per level) with random signs, so a higher level is a larger move of every parameter.

``upstream`` (``view=H/V/S/ROT/TILT`` or ``upstream=true``): LIBERO-Plus's ``_view_H_V_S_ROT_TILT``
formula, step by step and in its order, from its nominal pose for the scene type (tabletop,
floor for libero_object, kitchen / living room / study for libero_10), rounding every component to
4 decimals after each step: V is a world-frame rotation by -V about the Y-parallel axis through the
pivot, applied before H about world Z through the origin (which always runs, so even
``0/0/100/0/0`` gives the rounded nominal pose); S/100 scales the pivot distance; ROT and TILT
rotate the orientation in the world frame (Z, then Y by -TILT) without moving the camera.
With ``upstream=true`` the five values are ``azimuth``=H, ``elevation``=V, ``distance_scale``=S/100,
``pan``=ROT, ``tilt``=TILT. fovy stays as it is unless given.

Non-obvious: LIBERO-Plus edits the MJCF at build time; here the same pose goes into ``cam_pos`` /
``cam_quat`` after each reset (the quaternion normalised as MuJoCo's compiler would), which the env
restores before the next reset.
"""

from __future__ import annotations

import functools
import json
import re
from pathlib import Path

import numpy as np

from perturbations._util import (band, fail, get_bool, get_float, get_level, number_list, obj_id,
                                 qaxis, qmul, qnorm, qrot, r4)
from perturbations.base import Perturbation

CAMERA = "agentview"
PIVOT = np.array([0.0, 0.0, 0.8])
# LIBERO-Plus nominal agentview (pos, quat wxyz) per problem class; equal to LIBERO's own.
_TABLETOP = ([0.6586131746834771, 0.0, 1.6103500240372423],
             [0.6380177736282349, 0.3048497438430786, 0.30484986305236816, 0.6380177736282349])
_FLOOR_Q = [0.6182166934013367, 0.3432307541370392, 0.3432314395904541, 0.6182177066802979]
NOMINAL = {
    "tabletop": _TABLETOP,
    "kitchen": _TABLETOP,
    "floor": ([0.8965773716836134, 5.216182733499864e-07, 0.65], _FLOOR_Q),
    "living_room": ([0.6065773716836134, 0.0, 0.96], _FLOOR_Q),
    "study": ([0.4586131746834771, 0.0, 1.6103500240372423], _TABLETOP[1]),
}
# Level bands: per level, the step of each magnitude.
STEPS = {"azimuth": 8.0, "elevation": 3.0, "distance_scale": 0.05, "pan": 1.0, "tilt": 1.0}


@functools.lru_cache(maxsize=64)
def scene_type(bddl_file: str) -> str:
    """The LIBERO problem class of a BDDL file, as a key of NOMINAL."""
    try:
        text = Path(bddl_file).read_text(encoding="utf-8")
    except OSError:
        return "tabletop"
    m = re.search(r"\(problem\s+(\S+?)\)", text, re.IGNORECASE)
    name = (m.group(1) if m else "").lower()
    if name.startswith("bench_plus_"):  # an assets.zip scene (bench.liberoplus_assets.prepare)
        from bench.sim.liberoplus_assets import SIDECAR

        try:  # its own class name says nothing: the sidecar names the LIBERO base class
            desc = json.loads((Path(bddl_file).parent / SIDECAR).read_text(encoding="utf-8"))
            name = str(desc.get("base") or desc.get("upstream_class") or "").lower()
        except (OSError, ValueError):
            pass
    for key in ("floor", "living_room", "study", "kitchen"):
        if key in name:
            return key
    return "tabletop"


def _r4v(v) -> np.ndarray:
    return np.array([r4(x) for x in v])


def _rot_y(q, p, deg):
    """Upstream's rotate_around_y: by -deg about the Y-parallel axis through the pivot."""
    r = qaxis([0, 1, 0], -deg)
    return qmul(r, qnorm(q)), qrot(r, np.asarray(p) - PIVOT) + PIVOT


def _rot_z(q, p, deg):
    """Upstream's rotate_around_z: by deg about world Z through the origin."""
    r = qaxis([0, 0, 1], deg)
    return qmul(r, qnorm(q)), qrot(r, p)


def upstream_pose(view, scene: str = "tabletop") -> tuple[np.ndarray, np.ndarray]:
    """(pos, quat wxyz) of LIBERO-Plus's ``_view_H_V_S_ROT_TILT`` camera, unnormalised as upstream."""
    h, v, s, rot, tilt = (float(x) for x in view)
    p0, q0 = (np.array(x, dtype=np.float64) for x in NOMINAL[scene])
    if v != 0:
        q, p = _rot_y(q0, p0, v)
        q, p = _rot_z(_r4v(q), _r4v(p), h)
    else:
        q, p = _rot_z(q0, p0, h)
    q, p = _r4v(q), _r4v(p)
    scale = s / 100.0
    if scale != 1.0:
        p = _r4v(PIVOT + (p - PIVOT) * scale)
    if rot != 0:
        q = _r4v(_rot_z(q, p, rot)[0])
    if tilt != 0:
        q = _r4v(_rot_y(q, p, tilt)[0])
    return p, q


def harness_pose(p0, q0, azimuth=0.0, elevation=0.0, distance_scale=1.0, pan=0.0, tilt=0.0):
    p, q = np.asarray(p0, dtype=np.float64), qnorm(q0)
    d = p - PIVOT
    axis = np.cross(d, [0.0, 0.0, 1.0])
    if elevation and np.linalg.norm(axis) > 1e-9:
        r = qaxis(axis, elevation)
        d, q = qrot(r, d), qmul(r, q)
    if azimuth:
        r = qaxis([0, 0, 1], azimuth)
        d, q = qrot(r, d), qmul(r, q)
    p = PIVOT + d * distance_scale
    if pan:
        q = qmul(qaxis([0, 0, 1], pan), q)
    if tilt:
        q = qmul(q, qaxis([1, 0, 0], tilt))
    return p, qnorm(q)


class CameraPerturbation(Perturbation):
    """Agentview orbit about LIBERO-Plus's pivot, distance, pan/tilt, fovy; or an upstream view."""

    name = "camera"
    dimension = "camera"
    visual_only = True
    params_schema = {"level": int, "azimuth": float, "elevation": float, "distance_scale": float,
                     "pan": float, "tilt": float, "fovy": float, "view": str, "upstream": bool}
    LIMITS = {"azimuth": (-360.0, 360.0), "elevation": (-80.0, 80.0),
              "distance_scale": (0.3, 3.0), "pan": (-360.0, 360.0), "tilt": (-360.0, 360.0)}

    def __init__(self, **params):
        super().__init__(**params)
        explicit = any(k in params for k in (*STEPS, "view"))
        self._level = get_level(self, params, default=None if explicit else 3)
        self._values = {k: get_float(self, params, k, *self.LIMITS[k]) for k in STEPS}
        self._fovy = get_float(self, params, "fovy", 5.0, 170.0)
        self._upstream = get_bool(self, params, "upstream") or "view" in params
        self._view = None
        if "view" in params:
            if any(self._values[k] is not None for k in STEPS):
                fail(self, "give either view or azimuth/elevation/distance_scale/pan/tilt")
            v = params["view"]
            if isinstance(v, str) and "_view_" in v:
                v = v.split("_view_")[1].split("_initstate_")[0]
            self._view = number_list(self, "view", v, 5)
            if not 10 <= self._view[2] <= 300:
                fail(self, f"view S is a percentage in [10, 300], got {self._view[2]:g}")

    def sample(self, rng: np.random.Generator) -> dict:
        vals = {"azimuth": 0.0, "elevation": 0.0, "distance_scale": 1.0, "pan": 0.0, "tilt": 0.0}
        if self._level is not None:
            for k, step in STEPS.items():
                x = band(rng, self._level, step)
                vals[k] = 1.0 + x if k == "distance_scale" else x
        for k, v in self._values.items():
            if v is not None:
                vals[k] = v
        out: dict = {"level": self._level}
        if self._upstream:
            view = self._view or [vals["azimuth"], vals["elevation"],
                                  vals["distance_scale"] * 100, vals["pan"], vals["tilt"]]
            out.update(mode="upstream", view=[round(float(x), 4) for x in view])
        else:
            out.update(mode="harness", **{k: round(v, 4) for k, v in vals.items()})
        if self._fovy is not None:
            out["fovy"] = self._fovy
        return out

    def pose(self, env, realised: dict) -> tuple[np.ndarray, np.ndarray]:
        """(pos, unit quat) the agentview gets; reads the (restored) nominal pose from the model."""
        m = env.model
        cid = obj_id(m, "camera", CAMERA)
        if realised.get("mode") == "upstream":
            p, q = upstream_pose(realised["view"], scene_type(env.bddl_file))
            return p, qnorm(q)
        keys = ("azimuth", "elevation", "distance_scale", "pan", "tilt")
        return harness_pose(m.cam_pos[cid].copy(), m.cam_quat[cid].copy(),
                            **{k: realised[k] for k in keys})

    def after_reset(self, env, realised: dict) -> None:
        m = env.model
        cid = obj_id(m, "camera", CAMERA)
        if cid < 0:
            return
        p, q = self.pose(env, realised)
        m.cam_pos[cid] = p
        m.cam_quat[cid] = q
        if realised.get("fovy") is not None:
            m.cam_fovy[cid] = realised["fovy"]
