"""LIBERO-Plus's five noise families against upstream's own outputs (tests/fixtures/golden/noise).

The fixture holds what LIBERO-plus's env_wrapper.py functions returned (before eaf6577:
``paper``; at 4976dc3: ``current``) on a real 256x256 agentview render and crops of it, at all
ten severities. How the draws were made equal: upstream draws from numpy's global RNG
(``np.random.uniform`` for the motion angle and the plasma map, ``np.random.randint(-d, d,
size=(2,))`` per pixel for glass blur); the fixture ran it with ``np.random`` replaced by the
draws ``numpy.random.default_rng(seed)`` gives the harness's calls (the same ``uniform`` calls;
per glass pass one ``integers(-d, d, size=(rows, cols, 2), dtype=int32)`` block, served to
upstream's per-pixel calls in its loop order). The fixture records those calls; the harness
must make exactly them (checked here), so both sides used the same numbers.

Orientation: upstream corrupts the raw (upside-down) render. The harness computes motion, zoom
and glass blur on the flipped image, and Gaussian blur and fog on the upright one: upstream was
fed the raw image for the first four (Gaussian blur is symmetric), and the upright one for fog
(its random map is not flipped in the harness: same draws, same map on the same pixels).

Tolerance per case: ``revision=paper|current`` is exact (every pixel), except zoom blur, within
one level in at most 2 % of the pixels (cv2.warpAffine samples at positions rounded to 1/32
pixel; ``zoom_reference``, upstream's arithmetic, is exact). The older ``legacy_sizes`` path
(float32, 8-bit motion blur) is within one level (glass blur: two) of the same outputs.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.core.errors import BenchError
from perturbations.noise import NoisePerturbation, corrupt, zoom_reference

DIR = Path(__file__).resolve().parent / "fixtures" / "golden" / "noise"
META = json.loads((DIR / "noise.json").read_text(encoding="utf-8"))
_CACHE: dict[str, np.ndarray] = {}


def arr(key: str) -> np.ndarray:
    if key not in _CACHE:
        info = META["arrays"][key]
        img = cv2.imread(str(DIR / info["file"]), cv2.IMREAD_COLOR)[..., ::-1]
        _CACHE[key] = np.ascontiguousarray(img).reshape(info["shape"])
    return _CACHE[key]


class Recorder:
    """A numpy Generator that logs its calls as the fixture does: [name, low, high, size]."""

    def __init__(self, seed: int):
        self.gen, self.calls = np.random.default_rng(seed), []

    def uniform(self, low=0.0, high=1.0, size=None):
        self.calls.append(["uniform", float(low), float(high),
                           None if size is None else list(np.atleast_1d(size))])
        return self.gen.uniform(low, high, size)

    def integers(self, low, high=None, size=None, dtype=np.int64):
        self.calls.append(["integers", float(low), float(high), list(size)])
        return self.gen.integers(low, high, size=size, dtype=dtype)


CASES = [(c, rev) for c in META["cases"] for rev in c["revisions"]]


def _id(case):
    c, rev = case
    return f"{c['family']}-{c['input'][6:]}-s{c['severity']}-{rev}"


def run(c, **kw):
    rng = Recorder(c["seed"])
    out = corrupt(arr(c["input"]), c["family"], c["severity"], rng, **kw)
    return out, rng.calls


def test_fixture_arrays_are_what_upstream_returned():
    for key, info in META["arrays"].items():
        assert hashlib.sha256(arr(key).tobytes()).hexdigest() == info["sha256"], key


@pytest.mark.parametrize("case", CASES, ids=[_id(c) for c in CASES])
def test_revision_matches_upstream(case):
    c, rev = case
    want = arr(c["key"])[c["severity"] - 1]
    got, calls = run(c, revision=rev)
    assert calls == c["calls"], "the harness drew other numbers than the fixture fed upstream"
    diff = np.abs(got.astype(int) - want.astype(int))
    if c["family"] == "zoom_blur":  # cv2's 1/32-pixel sampling positions
        assert diff.max() <= 1 and (diff > 0).mean() < 0.02, (diff.max(), (diff > 0).mean())
    else:
        assert diff.max() == 0, f"{(diff > 0).sum()} pixels differ, by up to {diff.max()}"


@pytest.mark.parametrize("sev", range(1, 11))
def test_zoom_reference_is_upstreams_arithmetic(sev):
    c = next(c for c in META["cases"] if c["family"] == "zoom_blur" and c["severity"] == sev)
    raw = np.ascontiguousarray(arr(c["input"])[::-1, ::-1])
    np.testing.assert_array_equal(zoom_reference(raw, sev)[::-1, ::-1],
                                  arr(c["key"])[sev - 1])


# the older switch: legacy_sizes=true is the paper's sizes, false the current glass shuffle
LEGACY_TOL = {"motion_blur": 1, "gaussian_blur": 1, "zoom_blur": 1, "fog": 1, "glass_blur": 2}


#: legacy_sizes=false draws fog's map at 128 px where upstream crops 256: the next test
LEGACY_CASES = [(c, rev) for c, rev in CASES
                if not (c["family"] == "fog" and c["input"] != "input_256" and rev == "current")]


@pytest.mark.parametrize("case", LEGACY_CASES, ids=[_id(c) for c in LEGACY_CASES])
def test_legacy_sizes_is_within_a_level(case):
    c, rev = case
    got, calls = run(c, legacy_sizes=rev == "paper")
    assert calls == c["calls"]
    diff = np.abs(got.astype(int) - arr(c["key"])[c["severity"] - 1].astype(int))
    assert diff.max() <= LEGACY_TOL[c["family"]], (diff.max(), (diff > 0).sum())


def test_legacy_sizes_false_fog_on_small_images_is_not_upstreams():
    """Known and kept for existing run dirs: legacy_sizes=false draws a 128x128 map on a
    128 px image where upstream (both revisions that run there) crops its 256x256 one."""
    c = next(c for c in META["cases"] if c["key"] == "fog_input_128_current")
    _, calls = run(c, legacy_sizes=False)
    assert len(calls) < len(c["calls"])
    got, _ = run(c, revision="current")
    np.testing.assert_array_equal(got, arr(c["key"])[c["severity"] - 1])


def test_where_upstream_paper_crashes_paper_gives_currents_output():
    """Upstream's paper fog only runs on 256x256 images and its glass blur on 224 px and more
    (the errors are in the fixture); there revision=paper gives what current gives."""
    errs = META["upstream_errors"]
    assert errs["paper/fog/input_128"].startswith("ValueError")
    assert errs["paper/glass_blur/input_64x96"].startswith("IndexError")
    for key in ("fog_input_128_current", "glass_blur_input_64x96_current"):
        c = next(c for c in META["cases"] if c["key"] == key and c["severity"] == 4)
        got, calls = run(c, revision="paper")  # glass: the 224 bound clipped to the image
        assert calls == c["calls"]
        np.testing.assert_array_equal(got, arr(key)[3])


# --- the perturbation's parameters ----------------------------------------------------------------
def test_revision_is_recorded_and_legacy_dicts_are_unchanged():
    rng = np.random.default_rng(0)
    assert NoisePerturbation(code=45).sample(rng) == {
        "level": 3, "kind": "glass_blur", "severity": 5, "wrist": False, "code": 45,
        "legacy_sizes": True}
    assert NoisePerturbation(code=45, legacy_sizes=False).sample(rng)["legacy_sizes"] is False
    assert "legacy_sizes" not in NoisePerturbation(code=5).sample(rng)
    r = NoisePerturbation(code=45, revision="current").sample(rng)
    assert r["revision"] == "current" and "legacy_sizes" not in r
    assert NoisePerturbation(code=5, revision="paper").sample(rng)["revision"] == "paper"
    assert "revision" not in NoisePerturbation(kind="jpeg", revision="paper").sample(rng)
    with pytest.raises(BenchError, match="not both"):
        NoisePerturbation(code=45, revision="paper", legacy_sizes=True)
    with pytest.raises(BenchError, match="revision must be one of"):
        NoisePerturbation(code=45, revision="2025")


def test_observation_follows_the_realised_revision():
    c = next(c for c in META["cases"] if c["key"] == "glass_blur_input_256_current"
             and c["severity"] == 9)
    p = NoisePerturbation(code=49, revision="current")
    realised = p.sample(np.random.default_rng(0))
    out = p.observation({"agentview": arr("input_256")}, realised, np.random.default_rng(c["seed"]))
    np.testing.assert_array_equal(out["agentview"], arr(c["key"])[8])
    # a 0.4.0 row (no revision key) still means legacy_sizes, as before
    old = {"level": 5, "kind": "glass_blur", "severity": 9, "wrist": False, "code": 49,
           "legacy_sizes": True}
    out = p.observation({"agentview": arr("input_256")}, old, np.random.default_rng(c["seed"]))
    np.testing.assert_array_equal(out["agentview"],
                                  corrupt(arr("input_256"), "glass_blur", 9,
                                          np.random.default_rng(c["seed"]), True))
