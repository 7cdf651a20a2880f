"""Small, exact statistics for success rates (pure functions, no numpy needed)."""

from __future__ import annotations

import math
import random


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval for k successes in n trials (95% by default)."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def mean(xs):
    xs = list(xs)
    return sum(xs) / len(xs) if xs else float("nan")


def std(xs):
    """Sample standard deviation (n-1); 0 for a single value."""
    xs = list(xs)
    if len(xs) < 2:
        return 0.0
    m = mean(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def _units(d: list[int], clusters=None) -> list[tuple[int, int]]:
    """(sum of differences, pairs) per resampling unit: each pair, or each cluster of pairs."""
    if clusters is None:
        return [(x, 1) for x in d]
    clusters = list(clusters)
    if len(clusters) != len(d):
        raise ValueError(f"{len(clusters)} cluster labels for {len(d)} pairs")
    agg: dict = {}
    for x, c in zip(d, clusters):
        s, n = agg.get(c, (0, 0))
        agg[c] = (s + x, n + 1)
    return list(agg.values())


def _resample(units: list[tuple[int, int]], rng: random.Random) -> float:
    m, s, n = len(units), 0, 0
    for _ in range(m):
        us, un = units[rng.randrange(m)]
        s, n = s + us, n + un
    return s / n


def paired_bootstrap(a: list[int], b: list[int], n_boot: int = 2000, seed: int = 0,
                     clusters=None):
    """Difference mean(a) - mean(b) over paired outcomes with a 95% percentile interval. With
    ``clusters`` (a label per pair) whole clusters are resampled, not pairs: the pairs of one
    scene under several seeds are not independent draws."""
    n = len(a)
    if n == 0:
        return (float("nan"), float("nan"), float("nan"))
    d = [x - y for x, y in zip(a, b)]
    units = _units(d, clusters)
    rng = random.Random(seed)
    boots = sorted(_resample(units, rng) for _ in range(n_boot))
    return (sum(d) / n, boots[int(0.025 * n_boot)], boots[int(0.975 * n_boot) - 1])


def stratified_bootstrap(groups: list[list[tuple]], n_boot: int = 2000, seed: int = 0):
    """The unweighted mean over groups of each group's paired difference, with a 95% percentile
    interval from resampling within each group (each keeps its number of units). A pair is
    (a, b), or (a, b, cluster) to resample clusters of pairs as ``paired_bootstrap`` does."""
    groups = [g for g in groups if g]
    if not groups:
        return (float("nan"), float("nan"), float("nan"))
    units = [_units([p[0] - p[1] for p in g], [p[2] for p in g] if len(g[0]) > 2 else None)
             for g in groups]
    rng = random.Random(seed)
    est = sum(sum(s for s, _ in u) / sum(n for _, n in u) for u in units) / len(units)
    boots = sorted(sum(_resample(u, rng) for u in units) / len(units) for _ in range(n_boot))
    return (est, boots[int(0.025 * n_boot)], boots[int(0.975 * n_boot) - 1])


def mcnemar_p(b_only: int, a_only: int) -> float:
    """Exact two-sided McNemar test on the discordant pairs."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    k = min(a_only, b_only)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)
