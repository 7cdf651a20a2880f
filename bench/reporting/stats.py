"""Small, exact statistics for success rates (pure functions; the bootstraps resample with numpy:
a LIBERO-Plus comparison has ~10,000 scenes per side)."""

from __future__ import annotations

import math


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


def seed_mean(xs, seeds=None) -> float:
    """The mean over seeds of each seed's mean (a report cell's rate), or the plain mean without
    ``seeds`` (a label per value); the two agree when every seed has as many values."""
    xs = list(xs)
    if not xs:
        return float("nan")
    return _value(_units(xs, None, None if seeds is None else _one_seed(list(seeds))))


def _units(d: list[int], clusters=None, seeds=None) -> list[tuple]:
    """(sum of differences, pairs) per resampling unit: each pair, or each cluster of pairs;
    with ``seeds`` (several labels), per unit one such (sum, pairs) per seed."""
    if clusters is None:
        clusters = range(len(d))
    clusters = list(clusters)
    if len(clusters) != len(d):
        raise ValueError(f"{len(clusters)} cluster labels for {len(d)} pairs")
    if seeds is None:
        agg: dict = {}
        for x, c in zip(d, clusters):
            s, n = agg.get(c, (0, 0))
            agg[c] = (s + x, n + 1)
        return list(agg.values())
    order = {s: i for i, s in enumerate(sorted(set(seeds), key=str))}
    per: dict = {}
    for x, c, s in zip(d, clusters, seeds, strict=True):
        u = per.setdefault(c, [[0, 0] for _ in order])
        u[order[s]][0] += x
        u[order[s]][1] += 1
    if all(len({n for _, n in u}) == 1 for u in per.values()):
        # each unit holds as many pairs of every seed: the mean over seeds is the pooled mean,
        # in every resample too, so the faster pooled units give the same numbers
        return [(sum(s for s, _ in u), sum(n for _, n in u)) for u in per.values()]
    return [tuple(map(tuple, u)) for u in per.values()]


def _value(units: list[tuple]) -> float:
    """The statistic of a set of units: the pooled mean, or the mean over seeds of each seed's
    mean where the units are per seed."""
    if not units or not isinstance(units[0][0], tuple):
        return sum(s for s, _ in units) / sum(n for _, n in units)
    tot = [[0, 0] for _ in units[0]]
    for u in units:
        for t, (s, n) in zip(tot, u):
            t[0] += s
            t[1] += n
    return mean(s / n for s, n in tot if n)


def _boot(units: list[tuple], rng, n_boot: int):
    """The statistic (``_value``) of ``n_boot`` resamples of the units, drawn with replacement,
    as a numpy array: the pooled mean, or the mean over seeds of each seed's mean (a seed no
    drawn unit has pairs of is left out of that resample's mean)."""
    import numpy as np

    arr = np.array(units, dtype=np.int64)  # (m, 2) pooled, or (m, seeds, 2)
    m = len(arr)
    out = []
    for start in range(0, n_boot, 200):
        idx = rng.integers(0, m, size=(min(200, n_boot - start), m))
        tot = arr[idx].sum(axis=1)  # (b, 2) or (b, seeds, 2)
        if arr.ndim == 3:
            with np.errstate(invalid="ignore", divide="ignore"):
                rates = tot[..., 0] / tot[..., 1]
            out.append(np.nanmean(rates, axis=1))
        else:
            out.append(tot[:, 0] / tot[:, 1])
    return np.concatenate(out)


def _interval(boots, n_boot: int) -> tuple[float, float]:
    """The 95% percentile interval of sorted bootstrap statistics."""
    return float(boots[int(0.025 * n_boot)]), float(boots[int(0.975 * n_boot) - 1])


def _one_seed(seeds):
    return None if seeds is None or len(set(seeds)) < 2 else list(seeds)


def paired_bootstrap(a: list[int], b: list[int], n_boot: int = 2000, seed: int = 0,
                     clusters=None, seeds=None):
    """Difference mean(a) - mean(b) over paired outcomes with a 95% percentile interval. With
    ``clusters`` (a label per pair) whole clusters are resampled, not pairs: the pairs of one
    scene under several seeds are not independent draws. With ``seeds`` (a run seed per pair)
    the difference is the mean over seeds of each seed's, as a report cell averages seeds."""
    n = len(a)
    if n == 0:
        return (float("nan"), float("nan"), float("nan"))
    import numpy as np

    d = [x - y for x, y in zip(a, b)]
    units = _units(d, clusters, _one_seed(seeds))
    boots = np.sort(_boot(units, np.random.default_rng(seed), n_boot))
    return (_value(units), *_interval(boots, n_boot))


def stratified_bootstrap(groups: list[list[tuple]], n_boot: int = 2000, seed: int = 0):
    """The unweighted mean over groups of each group's paired difference, with a 95% percentile
    interval from resampling within each group (each keeps its number of units). A pair is
    (a, b), or (a, b, cluster) to resample clusters of pairs as ``paired_bootstrap`` does, or
    (a, b, cluster, seed) to weight each group's seeds equally as well."""
    groups = [g for g in groups if g]
    if not groups:
        return (float("nan"), float("nan"), float("nan"))
    units = [_units([p[0] - p[1] for p in g], [p[2] for p in g] if len(g[0]) > 2 else None,
                    _one_seed([p[3] for p in g]) if len(g[0]) > 3 else None)
             for g in groups]
    import numpy as np

    rng = np.random.default_rng(seed)
    est = sum(_value(u) for u in units) / len(units)
    boots = np.sort(sum(_boot(u, rng, n_boot) for u in units) / len(units))
    return (est, *_interval(boots, n_boot))


def cell_interval(xs, clusters, seeds, n_boot: int = 2000, seed: int = 0):
    """95% percentile interval of a report cell's rate (the mean over seeds of each seed's
    rate) from resampling clusters (scenes), a scene's seeds together; None with fewer than two
    clusters. Vectorised (numpy): a LIBERO-Plus dimension has ~1,400 scenes."""
    import numpy as np

    units = _units(list(xs), clusters, _one_seed(seeds))
    if len(units) < 2:
        return None
    return _interval(np.sort(_boot(units, np.random.default_rng(seed), n_boot)), n_boot)


def mcnemar_p(b_only: int, a_only: int) -> float:
    """Exact two-sided McNemar test on the discordant pairs."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    k = min(a_only, b_only)
    c = tail = 1  # C(n, 0); each next C(n, i) from the last, exactly (math.comb anew is slow)
    for i in range(1, k + 1):
        c = c * (n - i + 1) // i
        tail += c
    return min(1.0, 2 * (tail / 2 ** n))
