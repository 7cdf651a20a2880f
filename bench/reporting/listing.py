"""`bench list --suite S`: episodes per suite x dimension of a plan, without running it."""

from __future__ import annotations

import collections

from bench.core.errors import BenchError


def list_suite(suite: str, extra: dict, tasks=None) -> str:
    from bench.core.vocab import LIBERO_SUITES, canonical_suite
    from bench.sim.libero import suite_tasks, task_ids

    suite = canonical_suite(suite)
    if suite == "libero_plus":
        from bench.core.vocab import DIMENSIONS, PLUS_SUITES
        from bench.suites.liberoplus import select

        vs = select(extra, tasks)
        counts = collections.Counter((v["task_suite"], v["dimension"]) for v in vs)
        suites = [s for s in PLUS_SUITES if any(c[0] == s for c in counts)]
        return table(suites, list(DIMENSIONS), counts)
    if suite == "libero_plus_sweep":
        from bench.core.vocab import DIMENSIONS, PLUS_SUITES
        from bench.suites.liberoplus import sweep_plan
        from bench.core.config import RunConfig

        specs = sweep_plan(RunConfig(policy="noop", suite=suite, tasks=tasks, extra=extra))
        counts = collections.Counter((s.task_suite, s.dimension) for s in specs)
        suites = [s for s in PLUS_SUITES if any(c[0] == s for c in counts)]
        return table(suites, list(DIMENSIONS), counts)
    if suite in LIBERO_SUITES:
        listed = suite_tasks(suite)
        lines = [f"{suite}: {len(listed)} tasks x 50 init states"]
        lines += [f"  {listed[i].task_id:2d}  {listed[i].language}" for i in task_ids(suite, tasks)]
        return "\n".join(lines)
    raise BenchError(f"Unknown suite {suite!r} for list; try libero_plus, libero_plus_sweep or a "
                     "LIBERO suite")


def table(rows: list[str], cols: list[str], counts) -> str:
    head = ["suite"] + cols + ["all"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        vals = [counts.get((r, c), 0) for c in cols]
        out.append("| " + " | ".join([r] + [str(v) for v in vals] + [str(sum(vals))]) + " |")
    tot = [sum(counts.get((r, c), 0) for r in rows) for c in cols]
    out.append("| " + " | ".join(["all"] + [str(v) for v in tot] + [str(sum(tot))]) + " |")
    return "\n".join(out)
