"""Light: move, recolour, brighten/dim the scene lights, toggle shadows, switch lights off.

All edits are MuJoCo light arrays (``light_pos/dir/diffuse/specular/ambient/castshadow/active``),
restored by the env before every reset; the headlight is left alone, so a scene with its lights
off is dark but visible. LIBERO-Plus's own light variants are scene-xml swaps that need its
assets; this is the in-place counterpart.

Level L (mild to harsh), each from a disjoint band: all lights rotated together by 8 deg per level
about a random horizontal axis through the pivot (0, 0, 0.8); diffuse intensity multiplied by
exp(+-0.18 per level); a colour tint of saturation 0.06 per level; specular x (1 + 0.3 per level);
ambient + 0.03 per level; shadows on from level 3; at level 5 one light off.
Explicit keys override the drawn values: ``rotate`` (deg), ``direction`` ("x/y/z": every light
points that way), ``diffuse`` (scale), ``color`` ("r/g/b" multiplier), ``specular`` (scale),
``ambient`` (added grey, 0-1), ``shadows`` (bool), ``off`` (number of lights off, or ``all``).
"""

from __future__ import annotations

import colorsys
import math

import numpy as np

from perturbations._util import (band, fail, get_bool, get_float, get_level, number_list, qaxis,
                                 qrot)
from perturbations.base import Perturbation

PIVOT = np.array([0.0, 0.0, 0.8])


class LightPerturbation(Perturbation):
    """Scene light direction/position, colour, intensity, shadows and lights off."""

    name = "light"
    dimension = "light"
    visual_only = True
    params_schema = {"level": int, "rotate": float, "direction": str, "diffuse": float,
                     "color": str, "specular": float, "ambient": float, "shadows": bool,
                     "off": int}

    def __init__(self, **params):
        super().__init__(**params)
        explicit = set(params) - {"level"}
        self._level = get_level(self, params, default=None if explicit else 3)
        self._over = {
            "rotate": get_float(self, params, "rotate", -180, 180),
            "diffuse": get_float(self, params, "diffuse", 0, 10),
            "specular": get_float(self, params, "specular", 0, 10),
            "ambient": get_float(self, params, "ambient", 0, 1),
        }
        if "direction" in params:
            d = np.array(number_list(self, "direction", params["direction"], 3))
            if np.linalg.norm(d) < 1e-9:
                fail(self, "direction must be a non-zero vector")
            self._over["direction"] = [round(float(x), 4) for x in d / np.linalg.norm(d)]
        if "color" in params:
            c = number_list(self, "color", params["color"], 3)
            if not all(0 <= x <= 2 for x in c):
                fail(self, f"color components must be in [0, 2], got {params['color']!r}")
            self._over["color"] = c
        if "shadows" in params:
            self._over["shadows"] = get_bool(self, params, "shadows")
        if "off" in params:
            off = params["off"]
            if off == "all":
                self._over["off"] = 99
            elif isinstance(off, bool) or not isinstance(off, int) or off < 0:
                fail(self, f"off must be a number of lights >= 0 or 'all', got {off!r}")
            else:
                self._over["off"] = off

    def sample(self, rng: np.random.Generator) -> dict:
        out = {"level": self._level, "rotate": 0.0, "axis_azimuth": 0.0, "diffuse": 1.0,
               "color": [1.0, 1.0, 1.0], "specular": 1.0, "ambient": 0.0, "shadows": None,
               "off": 0, "off_start": 0}
        L = self._level
        if L is not None:
            hue = rng.uniform()
            sat = 0.06 * (L - 1 + rng.uniform(0.25, 1.0))
            out.update(
                rotate=band(rng, L, 8.0), axis_azimuth=float(rng.uniform(0, 360)),
                diffuse=math.exp(band(rng, L, 0.18)),
                color=list(colorsys.hsv_to_rgb(hue, sat, 1.0)),
                specular=1.0 + band(rng, L, 0.3, signed=False),
                ambient=band(rng, L, 0.03, signed=False),
                shadows=L >= 3, off=1 if L == 5 else 0, off_start=int(rng.integers(1 << 16)))
        out.update({k: v for k, v in self._over.items() if v is not None})
        return {k: ([round(float(x), 4) for x in v] if isinstance(v, list)
                    else round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}

    def after_reset(self, env, r: dict) -> None:
        m = env.model
        n = m.nlight
        if n == 0:
            return
        if r["rotate"]:
            a = math.radians(r["axis_azimuth"])
            q = qaxis([math.cos(a), math.sin(a), 0.0], r["rotate"])
            for i in range(n):
                m.light_pos[i] = qrot(q, m.light_pos[i] - PIVOT) + PIVOT
                m.light_dir[i] = qrot(q, m.light_dir[i])
        if "direction" in r:
            m.light_dir[:] = np.asarray(r["direction"])
        tint = np.asarray(r["color"])
        m.light_diffuse[:] = np.clip(m.light_diffuse * r["diffuse"] * tint, 0, None)
        m.light_specular[:] = m.light_specular * r["specular"]
        m.light_ambient[:] = np.clip(m.light_ambient + r["ambient"] * tint, 0, 1)
        if r["shadows"] is not None:
            m.light_castshadow[:] = 1 if r["shadows"] else 0
        for k in range(min(r["off"], n)):
            m.light_active[(r["off_start"] + k) % n] = 0
