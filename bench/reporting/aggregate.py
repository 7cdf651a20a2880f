"""Pure functions over episode rows: the column vocabulary, the Table of one benchmark's cells,
and the tables a report prints.

Definitions (the DreamWAM paper's):
- a cell's rate for one seed = successes / ok episodes of that seed (error rows are excluded and
  counted separately); the printed cell = the mean of the per-seed rates;
- Avg. = the unweighted mean of the printed cells of the row (LIBERO: the four suites; LIBERO-90,
  when present, is shown after Avg. and not averaged in);
- Pooled (LIBERO-Plus) = all successes / all ok episodes of the row over every seed, as
  LIBERO-Plus's own "Total".

A row is read here only through its fields and its ``_run`` (bench.reporting.load.Run: its
``complete`` and ``config``), so these functions work on any rows, loaded or made by hand.
"""

from __future__ import annotations

import collections
import dataclasses
import json

from bench.core.vocab import DIMENSIONS, LIBERO_SUITES, SUITE_COLUMNS
from bench.suites import get_suite
from bench.reporting import stats

#: the LIBERO table's averaged columns; LIBERO-90 (and any other clean suite) comes after Avg.
LIBERO_COLS = [s for s in LIBERO_SUITES if s != "libero_90"]
#: the LIBERO-Plus tables' columns: the seven dimensions
PLUS_COLS = list(DIMENSIONS)
PLUS_NAMES = {"camera": "Cam.", "robot": "Robot", "language": "Lang.", "light": "Light",
              "background": "Bg.", "noise": "Noise", "layout": "Layout"}
PARTIAL = "\u2020"  # dagger
UNEVEN = "\u2021"  # double dagger: the seeds of a cell cover different episodes
SUBSET = "\u00a7"  # section sign: fewer episodes per seed than the protocol's
#: each suite's whole protocol, episodes per seed and report column (the suites own them): a
#: LIBERO suite's every task x 50 init states, LIBERO-Plus's every official variant once
LIBERO_FULL = {n: c for n in LIBERO_SUITES for c in get_suite(n).full_counts().values()}
PLUS_FULL = get_suite("libero_plus").full_counts()


def label_of(row: dict) -> str:
    """The row's report label (bench.reporting.labels), or its policy name before labelling."""
    return row.get("_label") or row["policy"]


def _nested(depth: int, leaf):
    """A defaultdict ``depth`` levels deep over ``leaf``: counts[label][column][seed]."""
    return collections.defaultdict(leaf if depth == 1 else lambda: _nested(depth - 1, leaf))


class Table:
    """counts[label][column][seed] = [successes, ok episodes]; errors counted beside."""

    def __init__(self, title: str, columns: list[str], names: dict[str, str], digits: int,
                 after: list[str] = (), average: bool = True, full: dict[str, int] | None = None):
        self.title, self.columns, self.names, self.digits = title, columns, names, digits
        self.full = full or {}  # column -> the protocol's episodes per seed (the subset mark)
        self.after = list(after)  # shown after Avg., not averaged
        self.average = average
        self.counts = _nested(3, lambda: [0, 0])
        self.errors = collections.defaultdict(collections.Counter)
        #: err_seed[label][column][seed] = error rows (the bounds: errors_md)
        self.err_seed = _nested(2, collections.Counter)
        self.substitutes = collections.defaultdict(collections.Counter)
        #: partial[label] = columns holding rows from a run that has not finished, or error rows
        self.partial = collections.defaultdict(set)
        #: cover[label][column][seed] = the episodes (seed aside) the seed's ok rows are of
        self.cover = _nested(3, set)
        #: seen[label][column][seed] = the episodes (seed aside) of all its rows, errors too
        self.seen = _nested(3, set)
        #: outcomes[label][column] = (success, scene, seed) per ok row (the detail's interval)
        self.outcomes = _nested(2, list)

    def add(self, row: dict, column: str, label: str | None = None) -> None:
        pol = label or label_of(row)
        run = row.get("_run")
        # provisional: the run has not finished (or has no manifest to say), or this episode
        # ended in an error that `--retry-errors` may turn into a success or a failure
        if run is None or run.complete is not True or row["status"] != "ok":
            self.partial[pol].add(column)
        if row.get("fidelity") == "substitute":
            self.substitutes[pol][column] += 1
        scene = tuple(row.get(k) for k in ("suite", "task_suite", "task_id", "task_name",
                                           "init_state"))
        seed = int(row["seed"])
        self.seen[pol][column][seed].add(scene)
        # the episodes a seed's rate is over: its ok rows only, so a seed whose rows are all
        # (or partly) errors reads as covering other episodes (all errors: none), not as a
        # like-for-like seed
        self.cover[pol][column].setdefault(seed, set())
        if row["status"] != "ok":
            self.errors[pol][column] += 1
            self.err_seed[pol][column][seed] += 1
            return
        self.cover[pol][column][seed].add(scene)
        self.outcomes[pol][column].append((int(row["success"]), scene, int(row["seed"])))
        c = self.counts[pol][column][int(row["seed"])]
        c[0] += int(row["success"])
        c[1] += 1

    def cell(self, pol: str, col: str) -> float | None:
        seeds = self.counts[pol].get(col, {})
        rates = [k / n for k, n in seeds.values() if n]
        return stats.mean(rates) if rates else None

    def bounds(self, pol: str, col: str | None = None) -> tuple[float, float] | None:
        """The cell (or with no ``col`` the Avg.) if every error row were a failure, and if
        every one were a success: where the number can end once they are rerun. The first is
        how openpi's LIBERO loop counts an episode that raised."""
        if col is None:
            bs = [self.bounds(pol, c) for c in self.columns]
            bs = [b for b in bs if b is not None]
            return (stats.mean(b[0] for b in bs), stats.mean(b[1] for b in bs)) if bs else None
        ok, err = self.counts[pol].get(col, {}), self.err_seed[pol].get(col, {})
        lo, hi = [], []
        for seed in set(ok) | set(err):
            (k, n), e = ok.get(seed, (0, 0)), err.get(seed, 0)
            if n + e:
                lo.append(k / (n + e))
                hi.append((k + e) / (n + e))
        return (stats.mean(lo), stats.mean(hi)) if lo else None

    def avg(self, pol: str) -> float | None:
        vals = [self.cell(pol, c) for c in self.columns]
        vals = [v for v in vals if v is not None]
        return stats.mean(vals) if vals else None

    def uneven(self, pol: str, col: str) -> bool:
        """The cell's seeds cover different episodes (a run of fewer tasks or episodes per
        task), so its mean over seeds averages rates of unlike sets."""
        return len({frozenset(c) for c in self.cover[pol].get(col, {}).values()}) > 1

    def subset(self, pol: str, col: str) -> bool:
        """A seed of the cell ran fewer episodes than the protocol's (some tasks, init states or
        variants): a number of its own, not comparable with a full-protocol one."""
        full = self.full.get(col)
        return bool(full) and any(len(s) < full for s in self.seen[pol].get(col, {}).values())

    def seeds_differ(self, pol: str) -> bool:
        """The averaged columns hold different seeds (spatial over seeds 42 and 43, the other
        suites over 42 only), so Avg. would mix two-seed means with one-seed rates."""
        return len({frozenset(self.cover[pol][c]) for c in self.columns
                    if self.cover[pol].get(c)}) > 1

    def provisional(self, pol: str, col: str) -> bool:
        return col in self.partial[pol] or self.uneven(pol, col)

    def complete(self, pol: str) -> bool:
        """Every averaged column has rows (the runs behind them may still be partial)."""
        return all(self.cell(pol, c) is not None for c in self.columns)

    def final(self, pol: str) -> bool:
        """Every averaged column has rows, all from finished runs, its seeds over one set."""
        return (self.complete(pol) and not self.seeds_differ(pol)
                and not any(self.provisional(pol, c) for c in self.columns))

    def pooled(self, pol: str) -> tuple[int, int]:
        k = n = 0
        for col in self.columns:
            for kk, nn in self.counts[pol].get(col, {}).values():
                k, n = k + kk, n + nn
        return k, n

    def episodes(self, pol: str, col: str) -> int:
        """Rows of the cell, ok and error."""
        return sum(x[1] for x in self.counts[pol].get(col, {}).values()) + self.errors[pol][col]

    def policies(self) -> list[str]:
        return sorted(set(self.counts) | set(self.errors))

    def shown(self) -> list[str]:
        return self.columns + self.after


def _suite_name(s: str) -> str:
    return SUITE_COLUMNS.get(s, s)


def perturbed_column(r: dict) -> str:
    """--perturb rows: the run's perturbation spec (rows hold realised values, which vary per
    episode); official variants (libero_plus_sweep): dimension and level."""
    what = _perturb_spec(r) or (f"{r['dimension']} L{r['level']}" if r.get("level")
                                else r["dimension"])
    return f"{_suite_name(r['task_suite'])} {what}"


def _fill(rows: list[dict], clean: Table, plus: Table, by_suite: Table, by_level: Table,
          other: Table) -> None:
    """File each row into its tables: a LIBERO-Plus variant (also per suite and per level), a
    clean LIBERO episode, or a perturbed one (a column per suite and perturbation)."""
    for r in rows:
        label = label_of(r)
        if r["suite"] == "libero_plus":
            plus.add(r, r["dimension"])
            by_suite.add(r, r["dimension"], f"{label} / {r['task_suite']}")
            lvl = f"L{r['level']}" if r.get("level") else "no level"
            by_level.add(r, r["dimension"], f"{label} / {lvl}")
        elif r["dimension"] == "clean":
            clean.add(r, r["task_suite"])
        else:
            col = perturbed_column(r)
            if col not in other.columns:
                other.columns.append(col)
                other.names[col] = col
            other.add(r, col)


def build_tables(rows: list[dict], detail: bool = False,
                 waiting: list[tuple[str, str, list[str]]] = ()) -> list[Table]:
    """The report's tables that have rows; ``waiting`` (bench.reporting.labels.pending) marks
    the numbers a run with no row yet will join as provisional."""
    clean = Table("LIBERO", list(LIBERO_COLS), {**SUITE_COLUMNS}, 2, full=LIBERO_FULL)
    plus = Table("LIBERO-Plus", PLUS_COLS, PLUS_NAMES, 2, full=PLUS_FULL)
    by_suite = Table("LIBERO-Plus per suite", PLUS_COLS, PLUS_NAMES, 2)
    by_level = Table("LIBERO-Plus per level (difficulty, or layout level)", PLUS_COLS,
                     PLUS_NAMES, 2)
    other = Table("Perturbed (per perturbation, suite and level)", [], {}, 1, average=False)
    _fill(rows, clean, plus, by_suite, by_level, other)
    extra = sorted(({c for p in clean.counts for c in clean.counts[p]} |
                    {c for p in clean.errors for c in clean.errors[p]}) - set(LIBERO_COLS))
    clean.after = extra  # libero_90 (and any other clean suite): shown, not in Avg.
    for label, title, cols in waiting:
        t = {"LIBERO": clean, "LIBERO-Plus": plus}[title]
        if label in t.policies():
            t.partial[label].update(cols)
    other.columns.sort()
    tabs = (by_suite, by_level) if detail else ()
    return [t for t in (clean, plus, *tabs, other) if t.policies()]


# --- the benchmark a row is of, and per task / per variant groups -------------------------------
#: ``bench report --by``'s choices
BY = ("task", "variant")
#: the benchmarks in the order the report prints them
BENCHMARKS = ("LIBERO", "LIBERO-Plus", "LIBERO-Plus sweep", "Perturbed")
#: each group's fields (its key), per ``--by``
GROUP_FIELDS = {
    "task": ("benchmark", "task_suite", "task_id", "task_name", "dimension", "condition"),
    "variant": ("benchmark", "task_suite", "variant_id", "variant_name", "dimension", "level"),
}
#: the failures' end reasons (the worker's ``end_reason``), in the order they are printed; a row
#: without one (a run dir written before it was recorded) counts as "unknown"
END_REASONS = ("max_steps", "invalid_action", "sim_unstable", "error")
UNKNOWN = "unknown"
#: a failure whose best goal progress reached this is a near-miss (see Failures)
NEAR_MISS = 0.5


def benchmark_of(row: dict) -> str:
    """"LIBERO" (a clean LIBERO episode), "LIBERO-Plus" (an official variant),
    "LIBERO-Plus sweep" (libero_plus_sweep's seeded variants) or "Perturbed" (--perturb): the
    first two are the rows of the LIBERO and LIBERO-Plus tables, the last two the Perturbed
    table's (as ``_fill`` files them)."""
    if row["suite"] == "libero_plus":
        return "LIBERO-Plus"
    if row["dimension"] == "clean":
        return "LIBERO"
    return "LIBERO-Plus sweep" if row["suite"] == "libero_plus_sweep" else "Perturbed"


def table_column(row: dict) -> tuple[str, str]:
    """(table, column) as the report files the row: LIBERO-Plus dimension, LIBERO suite, or the
    Perturbed table's suite + perturbation spec."""
    if row["suite"] == "libero_plus":
        return "LIBERO-Plus", row["dimension"]
    if row["dimension"] == "clean":
        return "LIBERO", row["task_suite"]
    return "Perturbed", perturbed_column(row)


def _perturb_spec(row: dict) -> str:
    """A --perturb run's perturbation spec ("camera:azimuth=5"), or "" for a row of none."""
    spec = (row["_run"].config.get("perturb") if row.get("_run") else None) or []
    return "; ".join(f"{n}:" + ",".join(f"{k}={v}" for k, v in sorted(p.items())) if p else n
                     for n, p in spec)


_TASK_NAMES: dict[str, tuple[str, ...]] = {}
_VARIANT_IDS: dict[tuple[str, str], int] = {}


def base_task_name(task_suite: str, task_id) -> str:
    """A LIBERO task's name (a LIBERO-Plus row's task_name is its variant's), or "" where the
    suite or id is not LIBERO's."""
    if task_suite not in _TASK_NAMES:
        from bench.core.errors import BenchError
        from bench.sim.libero import suite_tasks

        try:
            _TASK_NAMES[task_suite] = tuple(t.name for t in suite_tasks(task_suite))
        except BenchError:
            _TASK_NAMES[task_suite] = ()
    names = _TASK_NAMES[task_suite]
    try:
        return names[int(task_id)]
    except (ValueError, IndexError):
        return ""


def variant_id(row: dict) -> str:
    """An official LIBERO-Plus variant's id (1-based, upstream's order within its suite): from
    the row's variant, else the official list by name; "" where neither has it."""
    try:
        v = json.loads(row.get("variant") or "{}")
    except ValueError:
        v = {}
    if isinstance(v, dict) and isinstance(v.get("id"), int):
        return str(v["id"])
    if not _VARIANT_IDS:
        from bench.core.errors import BenchError
        from bench.suites.liberoplus import variants

        try:
            _VARIANT_IDS.update({(x["task_suite"], x["name"]): x["id"] for x in variants()})
        except BenchError:
            _VARIANT_IDS[("", "")] = 0  # no official list here: look no further
    vid = _VARIANT_IDS.get((row["task_suite"], row.get("task_name") or ""))
    return "" if vid is None else str(vid)


def group_key(row: dict, by: str) -> tuple[str, ...]:
    """The row's group under ``--by`` (its GROUP_FIELDS' values, as text).

    - task: the task (suite, LIBERO task id and name) in its dimension ("clean" for LIBERO); a
      --perturb run's spec is its condition; a sweep's levels are pooled (``variant`` splits them).
    - variant: an official variant's id and name; the sweep's dimension and level, pooled over
      its tasks and suites (one point of a dose-response curve); a --perturb run's spec; a clean
      LIBERO suite is one group, "clean".
    """
    bench = benchmark_of(row)
    suite, dim = row["task_suite"], row["dimension"]
    if by == "task":
        name = base_task_name(suite, row["task_id"]) if bench == "LIBERO-Plus" else \
            row.get("task_name") or ""
        cond = _perturb_spec(row) if bench == "Perturbed" else ""
        return (bench, suite, str(row["task_id"]), name, dim, cond)
    level = str(row.get("level") or "")
    if bench == "LIBERO-Plus":
        return (bench, suite, variant_id(row), row.get("task_name") or "", dim, level)
    if bench == "LIBERO-Plus sweep":
        return (bench, "", "", f"{dim} L{level}" if level else dim, dim, level)
    if bench == "Perturbed":
        return (bench, suite, "", _perturb_spec(row) or perturbed_column(row), dim, level)
    return (bench, suite, "", "clean", dim, "")


def _order(v: str, known=()) -> tuple:
    """A sort key: a known name's place, then numbers as numbers, then text."""
    if v in known:
        return (0, known.index(v), 0, "")
    try:
        return (1, 0, float(v), "")
    except ValueError:
        return (2, 0, 0, v)


def group_order(key: tuple[str, ...]) -> tuple:
    bench, suite, ident, name, dim, last = key
    return (_order(bench, BENCHMARKS), _order(suite, LIBERO_SUITES), _order(ident),
            _order(dim, ("clean",) + DIMENSIONS), _order(last), name)


def build_groups(rows: list[dict], by: str,
                 waiting: list[tuple[str, str, list[str]]] = ()) -> Table:
    """A Table whose columns are the groups (``group_key``) of every row, errors included: each
    group's numbers are the Table's own (``cell`` the mean over seeds, marks and errors as the
    report's cells), so a group that is a whole column reads as the column does."""
    t = Table(f"per {by}", [], {}, 1, average=False)
    keys: set = set()
    for r in rows:
        k = group_key(r, by)
        keys.add(k)
        t.add(r, k)
    t.columns = sorted(keys, key=group_order)
    t.names = {k: " ".join(x for x in k if x) for k in t.columns}
    for label, title, cols in waiting:  # a run with no row yet will join these groups
        if label in t.policies():
            t.partial[label].update(k for k in t.columns if k[0] == title and (
                k[1] if title == "LIBERO" else k[4]) in cols)
    return t


@dataclasses.dataclass(frozen=True)
class Rate:
    """A cell's numbers: ``rate`` the mean over seeds of each seed's successes / ok episodes
    (Table.cell, what the report prints), ``successes`` / ``episodes`` pooled over seeds, and
    ``low``-``high`` the Wilson score 95% interval of that pooled proportion (stats.wilson;
    None without ok episodes)."""

    rate: float | None
    successes: int
    episodes: int
    low: float | None
    high: float | None
    errors: int
    final: bool


def rate_of(t: Table, pol: str, col) -> Rate:
    seeds = t.counts[pol].get(col, {})
    k = sum(v[0] for v in seeds.values())
    n = sum(v[1] for v in seeds.values())
    lo, hi = stats.wilson(k, n) if n else (None, None)
    return Rate(t.cell(pol, col), k, n, lo, hi, t.errors[pol][col], not t.provisional(pol, col))


def rates(t: Table) -> list[tuple[str, object, Rate]]:
    """(policy, column, Rate) of each of the table's cells that has rows, in print order."""
    return [(pol, col, rate_of(t, pol, col)) for pol in t.policies() for col in t.shown()
            if t.counts[pol].get(col) or t.errors[pol][col]]


# --- how failures ended -------------------------------------------------------------------------
def _fraction(v) -> float | None:
    """A goal fraction (0..1) as recorded, or None where the row has none (or an unreadable one)."""
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if 0.0 <= x <= 1.0 else None


@dataclasses.dataclass
class Failures:
    """The failed episodes of one (policy, benchmark, column): how they ended (``end_reason``;
    "unknown" for rows that do not record it) and how much of the BDDL goal held, at the end
    (``goal_final``) and at best (``goal_best``). A failure whose best is 0 never started (no
    goal predicate ever held); one whose best reached NEAR_MISS is a near-miss; in between,
    partial. ``episodes`` counts every ok row, ``error_rows`` the error rows beside them (they
    are neither successes nor failures)."""

    episodes: int = 0
    failures: int = 0
    error_rows: int = 0
    reasons: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    finals: list = dataclasses.field(default_factory=list)
    bests: list = dataclasses.field(default_factory=list)

    def add(self, row: dict) -> None:
        if row["status"] != "ok":
            self.error_rows += 1
            return
        self.episodes += 1
        if int(row["success"]):
            return
        self.failures += 1
        self.reasons[row.get("end_reason") or UNKNOWN] += 1
        for xs, field in ((self.finals, "goal_final"), (self.bests, "goal_best")):
            x = _fraction(row.get(field))
            if x is not None:
                xs.append(x)

    @property
    def mean_final(self) -> float | None:
        return stats.mean(self.finals) if self.finals else None

    @property
    def mean_best(self) -> float | None:
        return stats.mean(self.bests) if self.bests else None

    @property
    def never_started(self) -> int:
        return sum(1 for x in self.bests if x == 0)

    @property
    def near_misses(self) -> int:
        return sum(1 for x in self.bests if x >= NEAR_MISS)

    @property
    def partial(self) -> int:
        return len(self.bests) - self.never_started - self.near_misses


def failure_column(row: dict) -> str:
    """The failure breakdown's column: a LIBERO row's suite, any other row's dimension."""
    return row["task_suite"] if benchmark_of(row) == "LIBERO" else row["dimension"]


def failure_breakdown(rows: list[dict]) -> dict[tuple[str, str, str], Failures]:
    """Failures per (policy label, benchmark, column), every row counted (ok rows in
    ``episodes``, error rows in ``error_rows``), in print order."""
    out: dict[tuple[str, str, str], Failures] = collections.defaultdict(Failures)
    for r in rows:
        out[(label_of(r), benchmark_of(r), failure_column(r))].add(r)
    return dict(sorted(out.items(), key=lambda kv: (
        kv[0][0], _order(kv[0][1], BENCHMARKS),
        _order(kv[0][2], LIBERO_SUITES + ("clean",) + DIMENSIONS))))


def reason_columns(fails) -> list[str]:
    """The end reasons a breakdown prints: the known ones, any other a row names, unknown."""
    seen = {k for f in fails for k in f.reasons}
    return list(END_REASONS) + sorted(seen - set(END_REASONS) - {UNKNOWN}) + [UNKNOWN]
