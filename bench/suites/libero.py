"""LIBERO's own suites: every task x its 50 fixed init states, one episode per init state and
seed, optionally under user ``--perturb`` transforms."""

from __future__ import annotations

from typing import TYPE_CHECKING

from bench.core.errors import BenchError
from bench.core.spec import EpisodeSpec
from bench.core.vocab import SUITE_COLUMNS
from bench.sim.libero import suite_tasks, task_ids
from bench.suites.base import Suite

if TYPE_CHECKING:
    from bench.suites.config import RunConfig

#: LIBERO's init states per task
INIT_STATES = 50


def perturbation_fields(perturb: tuple) -> dict:
    """dimension / variant / level for user --perturb specs (validated by building them)."""
    from perturbations import PERTURBATIONS

    if not perturb:
        return {"dimension": "clean", "variant": {}, "level": None}
    names = [n for n, _ in perturb]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise BenchError(f"--perturb {', '.join(dup)} given more than once; give each "
                         "perturbation once, with all its keys (name:k=v,k2=v2)")
    dims, levels = [], []
    for name, params in perturb:
        cls = PERTURBATIONS.get(name)
        cls(**params)  # raises a one-line BenchError on bad keys or values
        dims.append(cls.dimension)
        if "level" in params:
            levels.append(int(params["level"]))
    return {"dimension": "+".join(dims), "variant": {n: p for n, p in perturb},
            "level": max(levels) if levels else None}


class LiberoSuite(Suite):
    """One LIBERO suite; its rows fill the LIBERO table's column of that suite."""

    table = "LIBERO"
    takes_episodes_per_task = True
    takes_perturb = True

    @property
    def column(self) -> str:
        return SUITE_COLUMNS[self.name]

    def plan(self, cfg: RunConfig) -> list[EpisodeSpec]:
        tasks = suite_tasks(self.name)
        pf = perturbation_fields(cfg.perturb)
        max_steps, wait, replan = cfg.resolved_protocol(self.name)
        specs = []
        for tid in task_ids(self.name, cfg.tasks):
            t = tasks[tid]
            for seed in cfg.seeds:
                for k in range(cfg.episodes_per_task):
                    specs.append(EpisodeSpec(
                        suite=self.name, task_suite=self.name, task_id=tid, task_name=t.name,
                        bddl_file=t.bddl_file, init_states_file=t.init_states_file,
                        init_state=k, instruction=t.language, seed=seed, policy=cfg.policy,
                        policy_config=cfg.policy_config, max_steps=max_steps, wait_steps=wait,
                        replan_steps=replan, image_size=cfg.image_size,
                        perturbations=tuple(cfg.perturb), **pf))
        return specs

    def describe(self, cfg: RunConfig) -> str:
        listed = suite_tasks(self.name)
        lines = [f"{self.name}: {len(listed)} tasks x {INIT_STATES} init states"]
        lines += [f"  {listed[i].task_id:2d}  {listed[i].language}"
                  for i in task_ids(self.name, cfg.tasks)]
        return "\n".join(lines)

    def full_counts(self) -> dict[str, int]:
        # LIBERO's task counts, known without importing LIBERO (the report needs no simulator)
        return {self.name: (90 if self.name == "libero_90" else 10) * INIT_STATES}


LIBERO_SPATIAL = LiberoSuite("libero_spatial")
LIBERO_OBJECT = LiberoSuite("libero_object")
LIBERO_GOAL = LiberoSuite("libero_goal")
LIBERO_10 = LiberoSuite("libero_10")
LIBERO_90 = LiberoSuite("libero_90")
