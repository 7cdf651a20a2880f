"""The shared vocabulary, defined once: suite names, the seven LIBERO-Plus dimensions, the
evaluation protocols (step limits, wait steps, replan cadence, first seed), the no-op action.

Non-obvious behaviours:
- The step limit excludes the wait steps: an episode may last ``wait_steps + max_steps`` env
  steps (openpi's ``while t < max_steps + num_steps_wait``; Fast-WAM adds its 30 on top too).
- ``libero_long`` is an alias of ``libero_10`` (the paper's "Long").
"""

from __future__ import annotations

import dataclasses

from bench.core.errors import BenchError

LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")


ALIASES = {"libero_long": "libero_10"}


# Display names for the LIBERO table (the paper's column order).
SUITE_COLUMNS = {"libero_spatial": "Spatial", "libero_object": "Object", "libero_goal": "Goal",
                 "libero_10": "Long", "libero_90": "LIBERO-90"}


@dataclasses.dataclass(frozen=True)
class Protocol:
    """How an episode is run: step limits per suite, no-op wait steps and replan cadence."""

    name: str
    max_steps: dict
    wait_steps: int
    replan_steps: int
    #: the first run seed (``--seeds N`` runs seed, seed + 1, ...)
    seed: int = 42
    #: a chunk shorter than replan_steps fails the episode (openpi's loop asserts its length);
    #: otherwise it runs whole and the policy is asked sooner (Fast-WAM's loop)
    strict_chunks: bool = False

    def limit(self, task_suite: str) -> int:
        return self.max_steps[task_suite]


PROTOCOLS = {
    "openpi": Protocol(
        "openpi",
        {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300,
         "libero_10": 520, "libero_90": 400},
        wait_steps=10,
        replan_steps=5,
        seed=7,  # openpi's examples/libero/main.py
        strict_chunks=True,
    ),
    "fastwam": Protocol(
        "fastwam",
        {"libero_spatial": 400, "libero_object": 400, "libero_goal": 400,
         "libero_10": 700, "libero_90": 700},
        wait_steps=30,
        replan_steps=10,
        seed=42,  # Fast-WAM / DreamWAM eval configs
    ),
}


NOOP_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)


def get_protocol(name: str) -> Protocol:
    if name not in PROTOCOLS:
        raise BenchError(f"Unknown protocol {name!r}. Available: {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name]


def canonical_suite(name: str) -> str:
    return ALIASES.get(name, name)



#: the LIBERO suites LIBERO-Plus perturbs
PLUS_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
#: the run suites whose rows are LIBERO-Plus variants (not PLUS_SUITES, the suites they perturb)
PLUS_RUN_SUITES = ("libero_plus", "libero_plus_sweep")


DIMENSIONS = ("camera", "robot", "language", "light", "background", "noise", "layout")

