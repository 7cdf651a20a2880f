"""Suites, registered like policies and perturbations: LIBERO's five suites, the official
LIBERO-Plus list and the seeded LIBERO-Plus-style sweep. ``plan(cfg)`` is the whole plan of a
run."""

from __future__ import annotations

from typing import TYPE_CHECKING

from bench.core.registry import Registry
from bench.core.vocab import ALIASES, LIBERO_SUITES, canonical_suite

if TYPE_CHECKING:
    from bench.core.spec import EpisodeSpec
    from bench.suites.base import Suite
    from bench.suites.config import RunConfig

SUITES = Registry("suite")
for _name in LIBERO_SUITES:
    SUITES.register(_name, f"bench.suites.libero:{_name.upper()}",
                    help=f"LIBERO {_name}: every task x 50 init states")
SUITES.register("libero_plus", "bench.suites.liberoplus:LIBERO_PLUS",
                help="the official LIBERO-Plus list: 10,030 variants, one trial each")
SUITES.register("libero_plus_sweep", "bench.suites.sweep:LIBERO_PLUS_SWEEP",
                help="seeded LIBERO-Plus-style variants of the LIBERO tasks at levels 1-5")


def names() -> list[str]:
    """Every suite name ``--suite`` takes, aliases included, in a stable order."""
    return [*LIBERO_SUITES[:4], "libero_long", LIBERO_SUITES[4], "libero_plus",
            "libero_plus_sweep"]


def get_suite(name: str) -> Suite:
    return SUITES.get(canonical_suite(name))


def plan(cfg: RunConfig) -> list[EpisodeSpec]:
    """The run's episode specs, ordered by scene (a worker reuses one built scene)."""
    return get_suite(cfg.suite).plan(cfg)


__all__ = ["ALIASES", "SUITES", "get_suite", "names", "plan"]
