"""RunConfig and the deterministic episode plan.

The plan is a list of EpisodeSpecs ordered by scene, so a worker reuses one built scene for every
episode and in-place variant of the same base task.
"""

from __future__ import annotations


from bench.core.errors import BenchError
from bench.core.config import RunConfig
from bench.core.spec import EpisodeSpec
from bench.core.vocab import LIBERO_SUITES, canonical_suite
from bench.sim.libero import suite_tasks, task_ids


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
        from bench.suites import liberoplus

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
