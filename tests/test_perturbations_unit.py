"""Perturbations without the simulator: parameters, errors, upstream formulas, noise kernels."""

import json

import numpy as np
import pytest

from bench.core.errors import BenchError
from perturbations import DIMENSIONS, PERTURBATIONS

ALL = [(d, {}) for d in DIMENSIONS] + [
    ("camera", {"view": "90/15/120/2/4"}), ("camera", {"azimuth": 10, "fovy": 50}),
    ("robot", {"index": 250, "mode": "start"}), ("robot", {"appearance": "red"}),
    ("language", {"kind": "reorder"}), ("language", {"text": "do the thing"}),
    ("light", {"off": "all", "shadows": True}), ("background", {"kind": "procedural", "level": 2}),
    ("noise", {"code": 37}), ("noise", {"kind": "jpeg", "level": 5, "wrist": True}),
    ("layout", {"shift": 0.05}),
]


@pytest.mark.parametrize("name,params", ALL)
def test_sample_is_pure_jsonable_and_has_level(name, params):
    cls = PERTURBATIONS.get(name)
    p = cls(**params)
    assert p.name == name and p.dimension == name and set(params) <= set(cls.params_schema)
    a = p.sample(np.random.default_rng(7))
    b = cls(**params).sample(np.random.default_rng(7))
    assert a == b and "level" in a
    assert json.loads(json.dumps(a)) == a


@pytest.mark.parametrize("name", DIMENSIONS)
def test_bad_keys_and_levels_are_one_line_errors_listing_keys(name):
    cls = PERTURBATIONS.get(name)
    for bad in ({"bogus": 1}, {"level": 0}, {"level": 6}, {"level": "high"}):
        with pytest.raises(BenchError) as e:
            cls(**bad)
        msg = str(e.value)
        assert "\n" not in msg and "Valid keys" in msg
        assert all(k in msg for k in cls.params_schema)


@pytest.mark.parametrize("name,params", [
    ("camera", {"view": "1/2/3"}), ("camera", {"view": "0/0/5/0/0"}), ("camera", {"azimuth": "x"}),
    ("robot", {"index": 0}), ("robot", {"index": 501}), ("robot", {"mode": "teleport"}),
    ("robot", {"appearance": "2/0/0"}), ("language", {"kind": "rhyme"}), ("light", {"off": -1}),
    ("background", {"kind": "paint"}), ("background", {"surfaces": "ceiling"}),
    ("background", {"texture": "no_such_texture"}), ("noise", {"kind": "snow"}),
    ("noise", {"code": 51}), ("noise", {"code": 12, "kind": "fog"}),
    ("noise", {"code": 12, "level": 4}), ("layout", {"shift": -0.1}),
])
def test_bad_values(name, params):
    with pytest.raises(BenchError):
        PERTURBATIONS.get(name)(**params)


def test_cli_perturb_specs_parse():
    from perturbations import parse_perturb

    assert parse_perturb("noise:kind=fog,level=2") == ("noise", {"kind": "fog", "level": 2})
    assert parse_perturb("camera:view=0/15/100/0/0")[1] == {"view": "0/15/100/0/0"}
    with pytest.raises(BenchError, match="Valid keys"):
        parse_perturb("camera:zoom=3")


# --- robot --------------------------------------------------------------------------------
def test_robot_vectors_match_liberoplus():
    from perturbations.robot import Q0, upstream_vectors

    v = upstream_vectors()
    assert v.shape == (500, 7)
    # MountedPanda1 / 101 / 500 in LIBERO-Plus's envs/robots/mounted_panda.py
    np.testing.assert_array_equal(v[0], [0.02097405, -0.16687568, 0.02734903, -2.38028663,
                                         -0.00988726, 2.21686563, 0.85208136])
    np.testing.assert_array_equal(v[100], [-0.03632438, -0.08814102, -0.04894533, -2.54247241,
                                           -0.10817123, 2.26886425, 0.69642025])
    np.testing.assert_array_equal(v[499], [-0.11827633, -0.04802337, 0.42756544, -2.2644154,
                                           -0.01062499, 2.18628575, 0.7065925])
    radii = np.linalg.norm(v - Q0, axis=1)
    np.testing.assert_allclose(radii, np.repeat([0.1, 0.2, 0.3, 0.4, 0.5], 100), atol=1e-7)


def test_robot_index_and_level_radius():
    from perturbations.robot import Q0, RobotPerturbation

    r = RobotPerturbation(index=250).sample(np.random.default_rng(0))
    assert r["level"] == 3 and r["radius"] == 0.3 and r["index"] == 250
    for lv in (1, 5):
        r = RobotPerturbation(level=lv).sample(np.random.default_rng(1))
        assert np.linalg.norm(np.array(r["qpos"]) - Q0) == pytest.approx(0.1 * lv, abs=1e-6)
    assert RobotPerturbation(appearance=True).visual_only
    assert not RobotPerturbation(level=2).visual_only


# --- camera -------------------------------------------------------------------------------
NOTES = {  # (H, V, S, ROT, TILT) -> (pos, quat) from the LIBERO-Plus notes (tabletop)
    (0, 15, 100, 0, 0): ([0.4264, 0, 1.7532], [0.6723, 0.219, 0.219, 0.6723]),
    (90, 0, 100, 0, 0): ([0, 0.6586, 1.6104], [0, 0, 0.4311, 0.9023]),
    (0, 0, 150, 0, 0): ([0.9879, 0, 2.0156], [0.638, 0.3048, 0.3048, 0.638]),
    (0, 0, 100, 10, 0): ([0.6586, 0, 1.6104], [0.58, 0.2771, 0.3302, 0.6912]),
    (0, 0, 100, 0, 10): ([0.6586, 0, 1.6104], [0.6622, 0.248, 0.248, 0.6622]),
    (0, 0, 100, 0, 0): ([0.6586, 0, 1.6104], [0.638, 0.3048, 0.3048, 0.638]),
}


@pytest.mark.parametrize("view", list(NOTES))
def test_camera_upstream_formula_on_nominal_pose(view):
    from perturbations.camera import upstream_pose

    p, q = upstream_pose(view, "tabletop")
    np.testing.assert_allclose(p, NOTES[view][0], atol=1e-9)
    np.testing.assert_allclose(q, NOTES[view][1], atol=1e-9)


def _scipy_upstream(view, p0, q0):
    """Upstream's helpers rewritten with scipy Rotation (xyzw), as an independent reference."""
    from scipy.spatial.transform import Rotation as R

    piv = np.array([0, 0, 0.8])

    def rq(q):
        return R.from_quat([q[1], q[2], q[3], q[0]])

    def wxyz(r):
        x = r.as_quat()
        return np.array([x[3], x[0], x[1], x[2]])

    def rnd(v):
        return np.array([round(float(x), 4) for x in v])

    def roty(q, p, d):
        r = R.from_rotvec(np.radians(-d) * np.array([0, 1, 0]))
        return rnd(wxyz(r * rq(q))), rnd(r.apply(p - piv) + piv)

    def rotz(q, p, d):
        r = R.from_euler("z", d, degrees=True)
        return rnd(wxyz(r * rq(q))), rnd(r.apply(p))

    h, v, s, rot, tilt = view
    q, p = (roty(q0, p0, v) if v else (q0, p0))
    q, p = rotz(q, p, h)
    if s / 100 != 1.0:
        p = rnd(piv + (p - piv) * s / 100)
    if rot:
        q = rotz(q, p, rot)[0]
    if tilt:
        q = roty(q, p, tilt)[0]
    return p, q


@pytest.mark.parametrize("scene", ["tabletop", "floor", "living_room", "study"])
def test_camera_upstream_formula_matches_scipy_reference(scene):
    import scipy  # noqa: F401
    from perturbations.camera import NOMINAL, upstream_pose

    rng = np.random.default_rng(3)
    p0, q0 = (np.array(x) for x in NOMINAL[scene])
    for _ in range(40):
        view = (int(rng.integers(0, 360)), int(rng.choice([0, 15])), int(rng.choice([100, 150])),
                int(rng.integers(0, 180)) * 2, int(rng.integers(0, 180)) * 2)
        p, q = upstream_pose(view, scene)
        rp, rq = _scipy_upstream(view, p0, q0)
        np.testing.assert_allclose(p, rp, atol=1.1e-4)
        # same rotation (either sign), up to one rounding step per component
        assert min(np.abs(q - rq).max(), np.abs(q + rq).max()) <= 2e-4


def test_camera_harness_orbit_keeps_pivot_distance():
    from perturbations.camera import NOMINAL, PIVOT, harness_pose

    p0, q0 = NOMINAL["tabletop"]
    p, q = harness_pose(p0, q0, azimuth=30, elevation=10)
    assert np.linalg.norm(p - PIVOT) == pytest.approx(np.linalg.norm(np.array(p0) - PIVOT))
    assert p[2] > p0[2] and p[1] > 0  # up, and counter-clockwise seen from above
    p2, _ = harness_pose(p0, q0, distance_scale=1.5)
    np.testing.assert_allclose(p2 - PIVOT, 1.5 * (np.array(p0) - PIVOT))


def test_camera_view_parsing():
    from perturbations.camera import CameraPerturbation

    a = CameraPerturbation(view="x_view_10_15_120_2_4_initstate_0").sample(None)
    b = CameraPerturbation(view=[10, 15, 120, 2, 4]).sample(None)
    c = CameraPerturbation(upstream=True, azimuth=10, elevation=15, distance_scale=1.2, pan=2,
                           tilt=4).sample(np.random.default_rng(0))
    assert a == b and a["view"] == c["view"] == [10, 15, 120, 2, 4] and a["mode"] == "upstream"


# --- noise --------------------------------------------------------------------------------
def test_noise_code_mapping():
    from perturbations.noise import NoisePerturbation, code_to_kind

    expect = {1: ("motion_blur", 1), 10: ("motion_blur", 10), 11: ("gaussian_blur", 1),
              20: ("gaussian_blur", 10), 21: ("zoom_blur", 1), 35: ("fog", 5), 41: ("glass_blur", 1),
              50: ("glass_blur", 10)}
    for code, ks in expect.items():
        assert code_to_kind(code) == ks
        r = NoisePerturbation(code=code).sample(np.random.default_rng(0))
        assert (r["kind"], r["severity"], r["code"]) == (*ks, code)
        assert r["level"] == (ks[1] + 1) // 2
    r = NoisePerturbation(kind="fog", level=2).sample(np.random.default_rng(0))
    assert r["severity"] == 4 and r["code"] == 34 and r["legacy_sizes"] is True
    assert NoisePerturbation(kind="jpeg", level=2).sample(np.random.default_rng(0))["severity"] == 2


def _scene(size=64, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    img = np.stack([xx * 255 // size, yy * 255 // size, ((xx // 8 + yy // 8) % 2) * 200], -1)
    return np.clip(img + rng.integers(0, 30, img.shape), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("kind", ["motion_blur", "gaussian_blur", "zoom_blur", "fog", "glass_blur",
                                  "gaussian_noise", "jpeg", "brightness", "contrast"])
def test_noise_kinds_shape_determinism_and_severity_order(kind):
    from perturbations.noise import SEVERITIES, corrupt

    img = _scene()
    keep = img.copy()
    sevs = [1, SEVERITIES[kind] // 2 + 1, SEVERITIES[kind]]
    effects = []
    for s in sevs:
        a = corrupt(img, kind, s, np.random.default_rng(5))
        b = corrupt(img, kind, s, np.random.default_rng(5))
        assert a.shape == img.shape and a.dtype == np.uint8 and np.array_equal(a, b)
        effects.append(np.abs(a.astype(int) - img).mean())
    assert np.array_equal(img, keep)  # input not mutated
    assert effects[0] < effects[1] < effects[2], effects


def test_motion_blur_matches_upstream_orientation():
    """Upstream blurs the raw (upside-down) render: corrupting upright == flip(blur(raw))."""
    from perturbations.noise import corrupt, motion_blur

    up = np.zeros((32, 32, 3), np.uint8)
    up[16, 16] = 255
    got = corrupt(up, "motion_blur", 3, np.random.default_rng(1))
    raw = motion_blur(np.ascontiguousarray(up[::-1, ::-1]), 3, np.random.default_rng(1))
    assert np.array_equal(got, raw[::-1, ::-1])
    # the streak is one-sided: ImageMagick samples forward along +x (raw), so the raw image is lit
    # at and *before* the source pixel; upright, after it
    cols = np.nonzero(got[..., 0].max(axis=0))[0]
    assert cols.min() == 16 and cols.max() > 16


def test_gaussian_blur_matches_skimage_convention():
    import scipy.ndimage as ndi
    from perturbations.noise import gaussian_blur

    img = _scene(48)
    for sigma in (1, 3):
        ref = np.stack([ndi.gaussian_filter(img[..., c] / 255.0, sigma, mode="nearest",
                                            truncate=4.0) for c in range(3)], -1)
        ref = (np.clip(ref, 0, 1) * 255).astype(np.uint8)
        got = gaussian_blur(img, sigma, None)
        assert np.abs(got.astype(int) - ref).max() <= 1


def test_zoom_blur_matches_scipy_zoom_reference():
    import scipy.ndimage as ndi
    from perturbations.noise import ZOOM, zoom_blur

    img = _scene(64)
    x = img / 255.0
    out = np.zeros_like(x)
    zs = np.arange(*ZOOM[2])
    for z in zs:
        ch = int(np.ceil(64 / z))
        top = (64 - ch) // 2
        zz = ndi.zoom(x[top:top + ch, top:top + ch], (z, z, 1), order=1)
        t = (zz.shape[0] - 64) // 2
        out += zz[t:t + 64, t:t + 64]
    ref = (np.clip((x + out) / (len(zs) + 1), 0, 1) * 255).astype(np.uint8)
    got = zoom_blur(img, 3, None)
    assert np.abs(got.astype(int) - ref).mean() < 1.0


def test_brightness_equals_hsv_value_shift():
    import colorsys

    from perturbations.noise import BRIGHT, brightness

    img = _scene(8)
    got = brightness(img, 3, None)
    for y, x in [(0, 0), (3, 5), (7, 7)]:
        h, s, v = colorsys.rgb_to_hsv(*(img[y, x] / 255.0))
        ref = np.array(colorsys.hsv_to_rgb(h, s, min(v + BRIGHT[2], 1.0)))
        assert np.abs(got[y, x] / 255.0 - ref).max() <= 1.5 / 255


@pytest.mark.parametrize("sev", [1, 3, 5, 7, 9])
@pytest.mark.parametrize("legacy", [False, True])
def test_glass_blur_shuffle_is_upstreams_sequential_loop(sev, legacy):
    """Upstream's loop, verbatim in its semantics: ``x[h, w], x[h2, w2] = x[h2, w2], x[h, w]``
    on numpy views is a copy, run pixel by pixel from the bottom right, so a moved value can
    move again. The harness's row-wise version must give the same pixels from the same
    draws (its rng's (dx, dy) per pixel in loop order)."""
    from perturbations.noise import GLASS, _gauss, _to_u8, glass_blur

    img = _scene(240 if legacy else 48, seed=sev)
    got = glass_blur(img, sev, np.random.default_rng(sev), legacy=legacy)
    sigma, d, iters = GLASS[sev - 1]
    x = _to_u8(_gauss(img.astype(np.float32) / 255, sigma))
    hl = wl = 224 if legacy else img.shape[0]
    rng = np.random.default_rng(sev)
    hs, ws = list(range(hl - d, d, -1)), list(range(wl - d, d, -1))
    for _ in range(iters):
        dxy = rng.integers(-d, d, size=(len(hs), len(ws), 2), dtype=np.int32)
        for r, h in enumerate(hs):
            for c, w in enumerate(ws):
                dx, dy = dxy[r, c]
                h2, w2 = h + dy, w + dx
                x[h, w], x[h2, w2] = x[h2, w2], x[h, w]
    want = _to_u8(_gauss(x.astype(np.float32) / 255, sigma))
    assert np.array_equal(got, want)


def test_fog_and_glass_size_switch():
    from perturbations.noise import corrupt

    img = _scene(256)
    legacy = corrupt(img, "glass_blur", 10, np.random.default_rng(0), legacy_sizes=True)
    fixed = corrupt(img, "glass_blur", 10, np.random.default_rng(0), legacy_sizes=False)
    # legacy shuffles raw rows/cols up to 224 only: upright, the first 256-224 rows are only blurred
    assert not np.array_equal(legacy, fixed)
    assert np.array_equal(legacy[:20], corrupt(img, "glass_blur", 10, np.random.default_rng(9),
                                               legacy_sizes=True)[:20])
    assert corrupt(_scene(100), "fog", 3, np.random.default_rng(0)).shape == (100, 100, 3)


# --- language -----------------------------------------------------------------------------
def word_edit_distance(a: str, b: str) -> int:
    a, b = a.split(), b.split()
    row = list(range(len(b) + 1))
    for i, wa in enumerate(a, 1):
        prev, row[0] = row[0], i
        for j, wb in enumerate(b, 1):
            prev, row[j] = row[j], min(row[j] + 1, row[j - 1] + 1, prev + (wa != wb))
    return row[-1]


def test_language_rewrites_are_deterministic_and_grow_with_level():
    from perturbations.language import LanguagePerturbation

    text = "pick up the black bowl between the plate and the ramekin and place it on the plate"
    dist = []
    for lv in range(1, 6):
        p = LanguagePerturbation(level=lv)
        r = p.sample(np.random.default_rng(0))
        out = p.instruction(text, r)
        assert out == p.instruction(text, p.sample(np.random.default_rng(0)))
        assert out != text
        dist.append(word_edit_distance(text, out))
    assert all(a < b for a, b in zip(dist, dist[1:])), dist
    p = LanguagePerturbation(text="Put the bowl away")
    assert p.instruction(text, p.sample(None)) == "Put the bowl away"
    for kind in ("synonym", "reorder", "clause", "verbose", "commonsense"):
        p = LanguagePerturbation(kind=kind)
        assert p.instruction("open the top drawer of the cabinet",
                             p.sample(np.random.default_rng(0))) != "open the top drawer of the cabinet"


def test_a_perturbation_given_twice_is_refused():
    """Rows record one variant per perturbation name, so a second spec would be untraceable."""
    from bench.core.errors import BenchError
    from bench.suites.libero import perturbation_fields

    with pytest.raises(BenchError, match="camera given more than once"):
        perturbation_fields((("camera", {"level": 1}), ("camera", {"level": 3})))
