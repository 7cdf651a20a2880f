"""RunConfig and the deterministic episode plan.

The plan is a list of EpisodeSpecs ordered by scene, so a worker reuses one built scene for every
episode and in-place variant of the same base task.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from bench.errors import BenchError
from bench.spec import EpisodeSpec
from bench.suites import LIBERO_SUITES, canonical_suite, get_protocol, suite_tasks, task_ids

DEFAULT_SEED = 42


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Everything that changes results (it is the manifest's ``config``; resume requires equality)."""

    policy: str
    suite: str
    seeds: tuple[int, ...] = (DEFAULT_SEED,)
    policy_config: dict = dataclasses.field(default_factory=dict)
    tasks: tuple[int, ...] | None = None
    episodes_per_task: int = 50
    protocol: str = "openpi"
    max_steps: int | None = None
    wait_steps: int | None = None
    replan_steps: int | None = None
    image_size: int = 256
    perturb: tuple = ()  # ((name, params), ...)
    extra: dict = dataclasses.field(default_factory=dict)  # suite-specific options (libero_plus)

    def __post_init__(self):
        if not self.seeds:
            raise BenchError("--seeds must be at least 1")
        if len(set(self.seeds)) != len(self.seeds):
            raise BenchError(f"--seed-list has duplicate seeds: {list(self.seeds)}")
        if not 1 <= self.episodes_per_task <= 50:
            raise BenchError(f"--episodes-per-task must be in 1..50 (LIBERO has 50 init states), "
                             f"got {self.episodes_per_task}")
        for name, v in (("--max-steps", self.max_steps), ("--replan-steps", self.replan_steps)):
            if v is not None and v < 1:
                raise BenchError(f"{name} must be >= 1, got {v}")
        if self.wait_steps is not None and self.wait_steps < 0:
            raise BenchError(f"--wait-steps must be >= 0, got {self.wait_steps}")
        if not 16 <= self.image_size <= 1024:
            raise BenchError(f"--image-size must be in 16..1024, got {self.image_size}")
        get_protocol(self.protocol)

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["seeds"] = list(self.seeds)
        d["tasks"] = list(self.tasks) if self.tasks is not None else None
        d["perturb"] = [[n, p] for n, p in self.perturb]
        return d

    def resolved_protocol(self, task_suite: str) -> tuple[int, int, int]:
        p = get_protocol(self.protocol)
        return (self.max_steps or p.limit(task_suite),
                p.wait_steps if self.wait_steps is None else self.wait_steps,
                self.replan_steps or p.replan_steps)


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


def plan(cfg: RunConfig) -> list[EpisodeSpec]:
    suite = canonical_suite(cfg.suite)
    if suite in ("libero_plus", "libero_plus_sweep"):
        from bench import liberoplus

        return liberoplus.plan(cfg)
    if suite not in LIBERO_SUITES:
        suite_tasks(suite)  # raises the unknown-suite error
    tasks = suite_tasks(suite)
    ids = task_ids(suite, cfg.tasks)
    pf = perturbation_fields(cfg.perturb)
    max_steps, wait, replan = cfg.resolved_protocol(suite)
    specs = []
    for tid in ids:
        t = tasks[tid]
        for seed in cfg.seeds:
            for k in range(cfg.episodes_per_task):
                specs.append(EpisodeSpec(
                    suite=suite, task_suite=suite, task_id=tid, task_name=t.name,
                    bddl_file=t.bddl_file, init_states_file=t.init_states_file, init_state=k,
                    instruction=t.language, seed=seed, policy=cfg.policy,
                    policy_config=cfg.policy_config, max_steps=max_steps, wait_steps=wait,
                    replan_steps=replan, image_size=cfg.image_size,
                    perturbations=tuple(cfg.perturb), **pf))
    return specs
