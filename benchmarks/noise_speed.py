"""Milliseconds per corruption on a 256x256 RGB image, every kind at its lowest and highest severity.

Prints figures only; it never passes or fails on a clock. Usage: python benchmarks/noise_speed.py
[--size 256] [--repeats 20]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from perturbations.noise import KINDS, SEVERITIES, corrupt


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=20)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    # A smooth image with edges, so the codecs and blurs do representative work.
    yy, xx = np.mgrid[0:a.size, 0:a.size]
    img = np.stack([(xx * 255 // a.size), (yy * 255 // a.size), ((xx ^ yy) & 255)], -1)
    img = np.clip(img + rng.integers(0, 20, img.shape), 0, 255).astype(np.uint8)
    print(f"{'kind':16s} {'sev':>3s} {'ms':>8s}   ({a.size}x{a.size}, median of {a.repeats})")
    for kind in KINDS:
        for sev in (1, SEVERITIES[kind]):
            corrupt(img, kind, sev, rng)  # warm-up
            ts = []
            for _ in range(a.repeats):
                t0 = time.perf_counter()
                corrupt(img, kind, sev, rng)
                ts.append((time.perf_counter() - t0) * 1e3)
            print(f"{kind:16s} {sev:3d} {np.median(ts):8.2f}")


if __name__ == "__main__":
    main()
