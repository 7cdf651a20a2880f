"""The LIBERO-Plus-style sweep: seeded variants of the LIBERO tasks in each dimension at levels
1-5, for dose-response curves (the harness's own design, not an upstream list)."""

from __future__ import annotations

import collections
import dataclasses
from typing import TYPE_CHECKING

from bench.core.errors import BenchError
from bench.core.spec import EpisodeSpec
from bench.core.vocab import DIMENSIONS, LIBERO_SUITES, PLUS_SUITES, canonical_suite
from bench.sim.libero import suite_tasks, task_ids
from bench.suites.base import Suite, SuiteOptions
from bench.suites.liberoplus import (_ranges, at_least_one, check_dimensions, count_table, flag,
                                     names_of, refuse_perturb)

if TYPE_CHECKING:
    from bench.suites.config import RunConfig


@dataclasses.dataclass(frozen=True)
class SweepOptions(SuiteOptions):
    """Which dimensions and levels the sweep runs, and how many init states per level."""

    dimensions: tuple[str, ...] | None = dataclasses.field(
        default=None, metadata=flag("libero_plus, libero_plus_sweep: comma-separated dimensions"))
    task_suites: tuple[str, ...] | None = dataclasses.field(
        default=None, metadata=flag("libero_plus, libero_plus_sweep: comma-separated LIBERO "
                                    "suites"))
    levels: str | None = dataclasses.field(
        default=None, metadata=flag("libero_plus_sweep: levels, e.g. 1-5"))
    episodes_per_level: int = dataclasses.field(
        default=1, metadata=flag("libero_plus_sweep: init states per task, dimension and level"))

    def __post_init__(self):
        dims = names_of(self.dimensions, "--dimensions")
        check_dimensions(dims)
        # the sweep runs its levels on any LIBERO suite and keeps the names as given (its run
        # dirs' configs hold them so)
        suites = names_of(self.task_suites, "--task-suites")
        bad = [x for x in suites or () if canonical_suite(x) not in LIBERO_SUITES]
        if bad:
            raise BenchError(f"--task-suites: {', '.join(bad)} is not a LIBERO suite; choose "
                             f"from {', '.join(LIBERO_SUITES)}")
        names_of([canonical_suite(x) for x in suites or ()], "--task-suites")
        object.__setattr__(self, "dimensions", dims)
        object.__setattr__(self, "task_suites", suites)
        at_least_one("episodes_per_level", self.episodes_per_level)
        if not 1 <= self.episodes_per_level <= 50:
            raise BenchError(f"--episodes-per-level must be in 1..50, got "
                             f"{self.episodes_per_level}")
        if self.levels is not None:
            object.__setattr__(self, "levels", str(self.levels))
            levels = sorted(_ranges(self.levels, "--levels"))
            if not set(levels) <= {1, 2, 3, 4, 5}:
                raise BenchError(f"--levels must be within 1-5, got {levels}")

    def as_extra(self) -> dict:
        out = {"episodes_per_level": self.episodes_per_level}
        for k in ("dimensions", "task_suites"):
            if getattr(self, k):
                out[k] = ",".join(getattr(self, k))
        if self.levels is not None:
            out["levels"] = self.levels
        return out

    @classmethod
    def from_extra(cls, extra: dict) -> SweepOptions:
        keys = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in extra.items() if k in keys})


class SweepSuite(Suite):
    """Its rows fill the LIBERO-Plus tables (per dimension and per level) as the sweep's own."""

    table = "LIBERO-Plus"
    options_type = SweepOptions

    def plan(self, cfg: RunConfig) -> list[EpisodeSpec]:
        refuse_perturb(cfg)
        opts = cfg.options
        dims = opts.dimensions or DIMENSIONS
        levels = sorted(_ranges(opts.levels or "1-5", "--levels"))
        specs = []
        for suite in opts.task_suites or PLUS_SUITES:
            tasks = suite_tasks(suite)
            max_steps, wait, replan = cfg.resolved_protocol(canonical_suite(suite))
            for tid in task_ids(suite, cfg.tasks):
                t = tasks[tid]
                for dim in dims:
                    for level in levels:
                        for e in range(opts.episodes_per_level):
                            for seed in cfg.seeds:
                                specs.append(EpisodeSpec(
                                    suite="libero_plus_sweep", task_suite=t.task_suite,
                                    task_id=tid, task_name=t.name, bddl_file=t.bddl_file,
                                    init_states_file=t.init_states_file, init_state=e,
                                    instruction=t.language, seed=seed, policy=cfg.policy,
                                    policy_config=cfg.policy_config, max_steps=max_steps,
                                    wait_steps=wait, replan_steps=replan,
                                    image_size=cfg.image_size, dimension=dim,
                                    variant={dim: {"level": level}},
                                    perturbations=((dim, {"level": level}),), level=level))
        return specs

    def describe(self, cfg: RunConfig) -> str:
        specs = self.plan(cfg)
        return count_table(collections.Counter((s.task_suite, s.dimension) for s in specs))


LIBERO_PLUS_SWEEP = SweepSuite("libero_plus_sweep")
