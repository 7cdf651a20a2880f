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


def paired_bootstrap(a: list[int], b: list[int], n_boot: int = 2000, seed: int = 0):
    """Difference mean(a) - mean(b) over paired outcomes with a 95% percentile interval."""
    n = len(a)
    if n == 0:
        return (float("nan"), float("nan"), float("nan"))
    d = [x - y for x, y in zip(a, b)]
    rng = random.Random(seed)
    boots = sorted(sum(d[rng.randrange(n)] for _ in range(n)) / n for _ in range(n_boot))
    return (sum(d) / n, boots[int(0.025 * n_boot)], boots[int(0.975 * n_boot) - 1])


def stratified_bootstrap(groups: list[list[tuple[int, int]]], n_boot: int = 2000, seed: int = 0):
    """The unweighted mean over groups of each group's paired difference, with a 95% percentile
    interval from resampling pairs within each group (the groups' sizes stay fixed)."""
    groups = [g for g in groups if g]
    if not groups:
        return (float("nan"), float("nan"), float("nan"))
    diffs = [[x - y for x, y in g] for g in groups]
    rng = random.Random(seed)

    def avg(ds):
        return sum(sum(d) / len(d) for d in ds) / len(ds)

    boots = sorted(avg([[d[rng.randrange(len(d))] for _ in d] for d in diffs])
                   for _ in range(n_boot))
    return (avg(diffs), boots[int(0.025 * n_boot)], boots[int(0.975 * n_boot) - 1])


def mcnemar_p(b_only: int, a_only: int) -> float:
    """Exact two-sided McNemar test on the discordant pairs."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    k = min(a_only, b_only)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)
