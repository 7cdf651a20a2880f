"""Noise: image corruptions on the agentview image (and the wrist image with ``wrist=true``).

Kinds: the five LIBERO-Plus ones (``code`` 1-50: 1-10 motion_blur, 11-20 gaussian_blur, 21-30
zoom_blur, 31-40 fog, 41-50 glass_blur, severity = code mod 10, 10 for multiples of 10) with
LIBERO-Plus's per-severity constants, plus ImageNet-C's gaussian_noise, jpeg, brightness and
contrast (5 severities). ``level`` L means severity 2L for the 10-severity kinds, L for the others.
Without ``kind`` or ``code`` the kind is drawn from the five LIBERO-Plus kinds.

Non-obvious behaviours:
- LIBERO-Plus corrupts the *raw* render, which is upside down, before the eval flips it. Our
  images are upright. Blurs with a symmetric kernel (gaussian, fog's additive map, brightness,
  contrast, jpeg up to block alignment) do not care. Motion blur does (ImageMagick's kernel is
  one-sided: the streak would point the other way), and so, by half a pixel, do zoom blur's
  floor-centred crop and glass blur's shift range [-d, d-1] and its 224 bound. Those three are
  computed on the flipped image and flipped back, so their pixels match upstream's orientation.
- ``revision`` picks the upstream code (LIBERO-plus's env_wrapper.py) the five kinds follow:
  ``paper`` is the code before its 2025-11-07 fix (eaf6577: what the paper and the wheel ran),
  ``current`` the code since (unchanged up to 4976dc3). Only fog and glass blur changed there,
  and only in their sizes. Glass blur: ``paper`` shuffles raw rows/cols d+1..224-d only
  (clipped to the image: upstream crashes on images under 224 there), ``current`` the whole
  image (d+1..H-d, d+1..W-d). Fog: both revisions use a 256x256 plasma map cropped to the
  image (``paper`` cropped it to 256x256, which only runs on 256x256 images, where the two
  agree; on images over 256 px both crash upstream, and the map here grows to the power of two
  covering the image). Motion, Gaussian and zoom blur are the same in both.
- ``legacy_sizes`` is the older switch and keeps its meaning for existing run dirs (a realised
  dict without ``revision``): true (the default) is the same as ``revision=paper``; false
  shuffles the whole image like ``current`` but draws fog's map at the power of two covering
  the image (smaller than upstream's 256 on images of 128 px and under). Give one or the other.
- Randomness (motion angle, fog map, glass shifts, gaussian noise) comes from the episode's frame
  generator, not the global ``np.random``: same episode, same corruption sequence.
- Glass blur's pixel shuffle reproduces upstream's sequential loop exactly: its "swap" of two
  numpy views is a copy, ``x[h, w] = x[h + dy, w + dx]``, in loop order (rows, then columns,
  from the bottom right), so a pixel can take a value already moved earlier in the pass and
  carry it on. It runs row by row: a row's sources in other rows are read as they stand, and
  chains within the row (a source to the right, already moved) are followed by pointer
  jumping. (Before 0.4 it was one gather from the unshuffled image: about a third milder.)
- Motion blur reimplements ImageMagick's MotionBlurImage kernel (width 2*ceil(radius)+1 taps,
  Gaussian weights exp(-i^2 / 2 sigma^2), offsets rounded along the angle) with cv2.filter2D and
  edge pixels repeated; zoom blur reproduces scipy.ndimage.zoom's corner-aligned mapping with
  cv2.warpAffine.
- With ``revision`` set, motion blur, Gaussian blur, fog and glass blur take an ``exact`` path
  that gives upstream's pixels bit for bit (tests/test_golden_noise.py compares them with
  upstream's own outputs): ImageMagick's Q16 rounding and the PNG round trip's truncation for
  motion blur, scipy's order of operations in double for the Gaussian filters, float64 for fog.
  Zoom blur keeps the fast path (within one level of upstream on ~1.5 % of the pixels: cv2
  samples at positions rounded to 1/32 px); ``zoom_reference`` is upstream's arithmetic, ~20x
  slower. Without ``revision`` (``legacy_sizes``) every kind computes exactly what it did in
  0.4.0: float32, within one level of upstream (glass blur two).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from perturbations._util import fail, get_bool, get_choice, get_int, get_level
from perturbations.base import Perturbation

CODE_KINDS = ("motion_blur", "gaussian_blur", "zoom_blur", "fog", "glass_blur")
KINDS = CODE_KINDS + ("gaussian_noise", "jpeg", "brightness", "contrast")
#: LIBERO-plus's env_wrapper.py before eaf6577 (2025-11-07) and since
REVISIONS = ("paper", "current")
SEVERITIES = {k: 10 for k in CODE_KINDS} | {k: 5 for k in KINDS[5:]}

MOTION = ((5, 2), (8, 3), (10, 4), (12, 5), (15, 6), (18, 8), (20, 10), (25, 12), (30, 15), (35, 20))
ZOOM = ((1, 1.11, .01), (1, 1.16, .01), (1, 1.21, .02), (1, 1.26, .02), (1, 1.31, .03),
        (1, 1.36, .01), (1, 1.41, .01), (1, 1.46, .02), (1, 1.51, .02), (1, 1.56, .03))
FOG = ((0.5, 3), (1.0, 2.8), (1.5, 2.5), (2.0, 2.2), (2.5, 2.0), (3.0, 1.8), (3.5, 1.6), (4.0, 1.5),
       (4.5, 1.4), (5.0, 1.3))
GLASS = ((0.5, 1, 3), (0.7, 1, 3), (0.9, 2, 3), (1.0, 2, 2), (1.1, 3, 2), (1.3, 3, 2), (1.5, 4, 2),
         (1.8, 4, 2), (2.2, 5, 1), (2.5, 5, 1))
NOISE_STD = (0.08, 0.12, 0.18, 0.26, 0.38)
JPEG_Q = (25, 18, 15, 10, 7)
BRIGHT = (0.1, 0.2, 0.3, 0.4, 0.5)
CONTRAST = (0.4, 0.3, 0.2, 0.1, 0.05)


def code_to_kind(code: int) -> tuple[str, int]:
    """LIBERO-Plus ``_noise_N`` -> (kind, severity 1-10)."""
    if not 1 <= code <= 50:
        raise ValueError(f"noise code must be in 1..50, got {code}")
    return CODE_KINDS[(code - 1) // 10], (code - 1) % 10 + 1


def _to_u8(x: np.ndarray) -> np.ndarray:
    """clip(x, 0, 1) * 255 truncated to uint8, as upstream's ``.astype(np.uint8)``."""
    return (np.clip(x, 0, 1) * 255).astype(np.uint8)


def _gauss(x: np.ndarray, sigma: float) -> np.ndarray:
    """skimage.filters.gaussian (mode='nearest', truncate=4) on a float image."""
    r = int(4.0 * sigma + 0.5)
    return cv2.GaussianBlur(x, (2 * r + 1, 2 * r + 1), sigma, borderType=cv2.BORDER_REPLICATE)


def motion_kernel(radius: float, sigma: float, angle: float) -> np.ndarray:
    """ImageMagick's one-sided motion kernel as a dense correlation kernel (raw orientation)."""
    width = int(2 * math.ceil(radius) + 1)
    i = np.arange(width, dtype=np.float64)
    k = np.exp(-(i * i) / (2 * sigma * sigma))
    k /= k.sum()
    px, py = width * math.sin(math.radians(angle)), width * math.cos(math.radians(angle))
    hyp = math.hypot(px, py)
    ox = np.ceil(i * py / hyp - 0.5).astype(int)
    oy = np.ceil(i * px / hyp - 0.5).astype(int)
    c = width
    kern = np.zeros((2 * width + 1, 2 * width + 1), np.float32)
    np.add.at(kern, (c + oy, c + ox), k)
    return kern


def _motion_exact(raw: np.ndarray, radius: float, sigma: float, angle: float) -> np.ndarray:
    """ImageMagick 6 (Q16) MotionBlurImage as upstream runs it: its kernel
    exp(-i^2 / 2 sigma^2) / (sqrt(2 pi) sigma) normalised by a running sum, correlated in
    double with the 16-bit values (v * 257), rounded to 16 bits, then truncated to 8 bits by
    the PNG round trip (``floor(q / 257)``). The correlation is cv2's, in double: the sum's
    order differs from ImageMagick's only in a double's last bits (equal to upstream's output
    on every golden case)."""
    width = int(2 * math.ceil(radius) + 1)
    k = [math.exp(-(i * i) / (2.0 * sigma * sigma)) / (2.5066282746310002 * sigma)
         for i in range(width)]
    norm = 0.0
    for v in k:
        norm += v
    a = math.pi * angle / 180.0  # ImageMagick's DegreesToRadians
    px, py = width * math.sin(a), width * math.cos(a)
    hyp = math.hypot(px, py)
    kern = np.zeros((2 * width + 1, 2 * width + 1), np.float64)
    for i in range(width):
        kern[width + math.ceil(i * px / hyp - 0.5), width + math.ceil(i * py / hyp - 0.5)] += \
            k[i] / norm
    f = cv2.filter2D(raw.astype(np.float64) * 257.0, -1, kern, borderType=cv2.BORDER_REPLICATE)
    return (np.floor(np.clip(f, 0.0, 65535.0) + 0.5) // 257).astype(np.uint8)


def motion_blur(raw: np.ndarray, sev: int, rng, exact: bool = False) -> np.ndarray:
    radius, sigma = MOTION[sev - 1]
    angle = rng.uniform(-45, 45)
    if exact:
        return _motion_exact(raw, radius, sigma, angle)
    kern = motion_kernel(radius, sigma, angle)
    return cv2.filter2D(raw, -1, kern, borderType=cv2.BORDER_REPLICATE)


def _gauss_exact(x: np.ndarray, sigma: float) -> np.ndarray:
    """skimage.filters.gaussian(x, sigma, channel_axis=-1) on a float64 image, to the bit:
    scipy.ndimage.gaussian_filter's kernel (radius int(4 sigma + 0.5), mode 'nearest') over
    axis 0 then axis 1, each tap pair summed as scipy's symmetric correlate1d sums it (centre
    first, then (x[i-j] + x[i+j]) * w[j] from the outermost j in). The order matters: a flat
    patch comes out a last bit under its level or not, and upstream truncates to uint8."""
    r = int(4.0 * sigma + 0.5)
    t = np.arange(-r, r + 1)
    wts = np.exp(-0.5 / (sigma * sigma) * t ** 2)
    wts = wts / wts.sum()
    out = np.asarray(x, np.float64)
    for axis in (0, 1):
        n = out.shape[axis]
        pad = [(0, 0)] * out.ndim
        pad[axis] = (r, r)
        p = np.pad(out, pad, mode="edge")
        sl = [slice(None)] * p.ndim

        def at(j):
            sl[axis] = slice(r + j, r + j + n)
            return p[tuple(sl)]

        acc = out * wts[r]
        for j in range(r, 0, -1):
            acc += (at(-j) + at(j)) * wts[r - j]
        out = acc
    return out


def gaussian_blur(img: np.ndarray, sev: int, rng, exact: bool = False) -> np.ndarray:
    if exact:
        return _to_u8(_gauss_exact(img / 255.0, float(sev)))
    return _to_u8(_gauss(img.astype(np.float32) / 255, float(sev)))


def zoom_reference(raw: np.ndarray, sev: int) -> np.ndarray:
    """Upstream's zoom_blur on a square raw uint8 image, to the bit (the golden tests check it
    against upstream's output); ``zoom_blur`` is the fast path, within one level of it.

    Each zoom is upstream's clipped_zoom: the centre crop, scipy.ndimage.zoom(order=1,
    mode='constant') as its C code computes it (coordinate k * (n-1)/(m-1), weights 1-t and
    1-(1-t), the four products (v * wy) * wx summed in double in its point order, zero outside
    the input), cast to float32, then the centre trim; the zooms summed in float32.
    About 20 times slower than ``zoom_blur``: the difference is cv2.warpAffine's sampling
    positions, rounded to 1/32 pixel."""
    h = raw.shape[0]
    x = (raw / 255.0).astype(np.float32)
    xc = np.ascontiguousarray(x.transpose(2, 0, 1))
    acc = np.zeros_like(xc)
    zooms = np.arange(*ZOOM[sev - 1])
    for z in zooms:
        ch = int(math.ceil(h / z))
        top = (h - ch) // 2
        out = int(round(ch * z))
        trim = (out - h) // 2
        cc = np.arange(trim, trim + h, dtype=np.float64) * ((ch - 1) / (out - 1))
        i0 = np.floor(cc).astype(np.intp)
        w0 = 1.0 - (cc - np.floor(cc))
        w1 = 1.0 - w0
        i1 = i0 + 1  # at most ch: the zero row and column (mode 'constant', cval 0)
        p = np.zeros((xc.shape[0], ch + 1, ch + 1), np.float64)
        p[:, :ch, :ch] = xc[:, top:top + ch, top:top + ch]
        r0 = p[:, i0, :]
        r0 *= w0[None, :, None]
        r1 = p[:, i1, :]
        r1 *= w1[None, :, None]
        z_out = r0[:, :, i0]
        z_out *= w0
        for r, idx, wx in ((r0, i1, w1), (r1, i0, w0), (r1, i1, w1)):  # scipy's point order
            t = r[:, :, idx]
            t *= wx
            z_out += t
        acc += z_out.astype(np.float32)
    return _to_u8((xc + acc) / (len(zooms) + 1)).transpose(1, 2, 0).copy()


def zoom_blur(raw: np.ndarray, sev: int, rng) -> np.ndarray:
    h, w = raw.shape[:2]
    zooms = np.arange(*ZOOM[sev - 1])
    x = raw.astype(np.float32) / 255
    acc = np.zeros_like(x)
    for z in zooms:
        ch = int(math.ceil(h / z))
        top = (h - ch) // 2
        out = int(round(ch * z))
        trim = (out - h) // 2
        s = (ch - 1) / (out - 1)  # scipy.ndimage.zoom maps corners to corners
        m = np.array([[s, 0, top + trim * s], [0, s, top + trim * s]], np.float64)
        acc += cv2.warpAffine(x, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)
    return _to_u8((x + acc) / (len(zooms) + 1))


def plasma_fractal(rng, mapsize: int = 256, decay: float = 3.0,
                   exact: bool = False) -> np.ndarray:
    """Diamond-square height map in [0, 1] (ImageNet-C's, with its wibble*U(-wibble, wibble)).
    ``exact`` adds the diamonds' four terms in upstream's grouping, (a + b) + (c + d)."""
    a = np.zeros((mapsize, mapsize), np.float64)
    step, wibble = mapsize, 100.0

    def noisy_mean(s):
        return s / 4 + wibble * rng.uniform(-wibble, wibble, s.shape)

    while step >= 2:
        half = step // 2
        corners = a[0::step, 0::step]
        sq = corners + np.roll(corners, -1, axis=0)
        sq = sq + np.roll(sq, -1, axis=1)
        a[half::step, half::step] = noisy_mean(sq)
        centres = a[half::step, half::step]
        corners = a[0::step, 0::step]
        if exact:
            a[0::step, half::step] = noisy_mean((centres + np.roll(centres, 1, axis=0))
                                                + (corners + np.roll(corners, -1, axis=1)))
            a[half::step, 0::step] = noisy_mean((centres + np.roll(centres, 1, axis=1))
                                                + (corners + np.roll(corners, -1, axis=0)))
        else:
            a[0::step, half::step] = noisy_mean(centres + np.roll(centres, 1, axis=0)
                                                + corners + np.roll(corners, -1, axis=1))
            a[half::step, 0::step] = noisy_mean(centres + np.roll(centres, 1, axis=1)
                                                + corners + np.roll(corners, -1, axis=0))
        step //= 2
        wibble /= decay
    a -= a.min()
    return a / a.max()


def fog(img: np.ndarray, sev: int, rng, legacy: bool = True, exact: bool = False) -> np.ndarray:
    a, decay = FOG[sev - 1]
    h, w = img.shape[:2]
    size = 1 << max(1, math.ceil(math.log2(max(h, w))))  # the power of two covering the image
    if legacy:
        size = max(size, 256)
    if exact:  # upstream's float64 throughout
        x = img / 255.0
        m = x.max()
        x = x + a * plasma_fractal(rng, size, decay, exact=True)[:h, :w, None]
        return _to_u8(x * m / (m + a))
    x = img.astype(np.float32) / 255
    m = x.max()
    x = x + a * plasma_fractal(rng, size, decay)[:h, :w, None].astype(np.float32)
    return _to_u8(x * m / (m + a))


def glass_blur(raw: np.ndarray, sev: int, rng, legacy: bool = True,
               exact: bool = False) -> np.ndarray:
    sigma, d, iters = GLASS[sev - 1]
    h, w = raw.shape[:2]
    if exact:  # upstream: np.uint8(gaussian(x / 255.) * 255), no clip (it stays in [0, 1])
        x = (_gauss_exact(raw / 255.0, sigma) * 255).astype(np.uint8)
    else:
        x = _to_u8(_gauss(raw.astype(np.float32) / 255, sigma))
    hl, wl = (min(224, h), min(224, w)) if legacy else (h, w)
    rows = np.arange(hl - d, d, -1)  # upstream's loop order: range(H - d, d, -1), both axes
    cols = np.arange(wl - d, d, -1)
    m = cols.size
    if rows.size and m:
        idx = np.arange(m)
        for _ in range(iters):
            # one (dx, dy) per pixel in loop order; randint's high bound is exclusive: [-d, d-1]
            dxy = rng.integers(-d, d, size=(rows.size, m, 2), dtype=np.int32)
            for r, h0 in enumerate(rows):
                dx, dy = dxy[r, :, 0], dxy[r, :, 1]
                src_w = np.clip(cols + dx, 0, w - 1)
                # what each pixel's source holds before this row moves: rows below are already
                # moved this pass, rows above not yet, this row not yet
                base = x[np.clip(h0 + dy, 0, h - 1), src_w]
                # a source in this row to the right (dx > 0) inside the loop is moved before
                # this pixel: it gives its new value, so follow the chain to its end
                ptr = np.where((dy == 0) & (dx > 0) & (idx - dx >= 0), idx - dx, idx)
                while True:
                    nxt = ptr[ptr]
                    if np.array_equal(nxt, ptr):
                        break
                    ptr = nxt
                x[h0, cols] = base[ptr]
    if exact:
        return _to_u8(_gauss_exact(x / 255.0, sigma))
    return _to_u8(_gauss(x.astype(np.float32) / 255, sigma))


def gaussian_noise(img, sev, rng):
    x = img.astype(np.float32) / 255
    return _to_u8(x + rng.standard_normal(x.shape, dtype=np.float32) * NOISE_STD[sev - 1])


def jpeg(img, sev, rng):
    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_Q[sev - 1]])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()


def brightness(img, sev, rng):
    """ImageNet-C: V += c in HSV. For fixed hue and saturation RGB is linear in V, so each pixel
    is scaled by (V + c) / V (a 256-entry table over V = max channel); black becomes grey c."""
    v = np.arange(256, dtype=np.float32) / 255
    vn = np.minimum(v + BRIGHT[sev - 1], 1.0)
    scale = np.where(v > 0, vn / np.maximum(v, 1e-12), 0).astype(np.float32)
    vmax = img.max(axis=2)
    out = img * scale[vmax][..., None] / 255
    out[vmax == 0] = vn[0]
    return _to_u8(out)


def contrast(img, sev, rng):
    x = img.astype(np.float32) / 255
    mean = x.mean(axis=(0, 1), keepdims=True)
    return _to_u8((x - mean) * CONTRAST[sev - 1] + mean)


# kind -> (function, computed in raw orientation, takes legacy flag)
FUNCS = {"motion_blur": (motion_blur, True, False), "gaussian_blur": (gaussian_blur, False, False),
         "zoom_blur": (zoom_blur, True, False), "fog": (fog, False, True),
         "glass_blur": (glass_blur, True, True), "gaussian_noise": (gaussian_noise, False, False),
         "jpeg": (jpeg, False, False), "brightness": (brightness, False, False),
         "contrast": (contrast, False, False)}
#: the kinds with an ``exact`` path (upstream's arithmetic to the bit), taken with ``revision``
EXACT = ("motion_blur", "gaussian_blur", "fog", "glass_blur")


def size_flags(legacy_sizes: bool = True, revision: str | None = None) -> dict[str, bool]:
    """The ``legacy`` flag fog and glass blur get: from ``revision`` where given, else from
    ``legacy_sizes`` (both kinds alike, as before ``revision`` existed)."""
    if revision is None:
        return {"fog": bool(legacy_sizes), "glass_blur": bool(legacy_sizes)}
    if revision not in REVISIONS:
        raise ValueError(f"noise revision must be one of {', '.join(REVISIONS)}, "
                         f"got {revision!r}")
    return {"fog": True, "glass_blur": revision == "paper"}


def corrupt(img: np.ndarray, kind: str, severity: int, rng: np.random.Generator,
            legacy_sizes: bool = True, revision: str | None = None) -> np.ndarray:
    """Corrupt one upright uint8 HxWx3 image; returns a new array. ``revision`` ("paper" or
    "current"), where given, decides the sizes instead of ``legacy_sizes``."""
    fn, raw, takes_legacy = FUNCS[kind]
    x = np.ascontiguousarray(img[::-1, ::-1]) if raw else img
    kw = {"exact": True} if revision is not None and kind in EXACT else {}
    if takes_legacy:
        out = fn(x, severity, rng, size_flags(legacy_sizes, revision)[kind], **kw)
    else:
        out = fn(x, severity, rng, **kw)
    return np.ascontiguousarray(out[::-1, ::-1]) if raw else out


class NoisePerturbation(Perturbation):
    """Image corruptions (LIBERO-Plus codes 1-50 and ImageNet-C kinds) on the agentview image."""

    name = "noise"
    dimension = "noise"
    visual_only = True
    params_schema = {"level": int, "kind": str, "code": int, "wrist": bool, "legacy_sizes": bool,
                     "revision": str}

    def __init__(self, **params):
        super().__init__(**params)
        self._kind = get_choice(self, params, "kind", KINDS)
        self._code = get_int(self, params, "code", 1, 50)
        self._wrist = get_bool(self, params, "wrist", False)
        self._legacy = get_bool(self, params, "legacy_sizes", True)
        self._revision = get_choice(self, params, "revision", REVISIONS)
        if self._revision is not None and "legacy_sizes" in params:
            fail(self, "give revision (paper or current) or legacy_sizes, not both")
        self._level = get_level(self, params, default=None if self._code else 3)
        if self._code is not None:
            kind, sev = code_to_kind(self._code)
            if self._kind not in (None, kind):
                fail(self, f"code {self._code} is {kind}, not {self._kind}")
            if "level" in params and self._level != math.ceil(sev / 2):
                fail(self, f"code {self._code} is severity {sev} (level {math.ceil(sev / 2)}), "
                           f"not level {self._level}")
            self._kind, self._sev, self._level = kind, sev, math.ceil(sev / 2)

    def sample(self, rng: np.random.Generator) -> dict:
        kind = self._kind or CODE_KINDS[int(rng.integers(len(CODE_KINDS)))]
        sev = self._sev if self._code else (2 * self._level if SEVERITIES[kind] == 10
                                            else self._level)
        out = {"level": self._level, "kind": kind, "severity": sev, "wrist": self._wrist}
        if kind in CODE_KINDS:
            out["code"] = CODE_KINDS.index(kind) * 10 + sev
        if kind in CODE_KINDS and self._revision is not None:
            out["revision"] = self._revision  # the upstream code the corruption follows
        elif kind in ("fog", "glass_blur"):
            out["legacy_sizes"] = self._legacy  # as before revision existed: rows keep it
        return out

    def observation(self, images: dict, realised: dict, rng: np.random.Generator) -> dict:
        out = dict(images)
        for key in ("agentview", "wrist") if realised.get("wrist") else ("agentview",):
            if key in out:
                out[key] = corrupt(out[key], realised["kind"], realised["severity"], rng,
                                   realised.get("legacy_sizes", True), realised.get("revision"))
        return out
