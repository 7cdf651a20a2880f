"""RunConfig: everything that changes results (the manifest's ``config``; a resume requires
equality)."""

from __future__ import annotations

import dataclasses
from typing import Any

from bench.core.errors import BenchError
from bench.core.spec import short_hash
from bench.core.vocab import canonical_suite, get_protocol
from bench.suites.base import SuiteOptions

DEFAULT_SEED = 42


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """What a run is: policy, suite and its typed options, seeds, tasks, protocol overrides.

    ``options`` is the suite's options dataclass (None: its defaults). ``as_dict`` is the
    manifest's form, the suite options under ``extra`` as 0.4.0 wrote them."""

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
    options: SuiteOptions | None = None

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
        from bench.suites import get_suite

        suite = get_suite(self.suite)
        if self.options is None:
            object.__setattr__(self, "options", suite.options())
        elif not isinstance(self.options, suite.options_type):
            raise BenchError(f"suite {suite.name} takes {suite.options_type.__name__}, got "
                             f"{type(self.options).__name__}")

    def as_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "options"}
        d["policy_config"] = dict(self.policy_config)
        d["seeds"] = list(self.seeds)
        d["tasks"] = list(self.tasks) if self.tasks is not None else None
        d["perturb"] = [[n, p] for n, p in self.perturb]
        d["extra"] = self.options.as_extra()
        return d

    def default_out(self) -> str:
        """results/<policy>_<suite>_<hash of the config>: the same command resumes the same dir
        (and --shard I/N processes started apart meet in one); another config gets another."""
        import re

        return "results/{}_{}_{}".format(re.sub(r"[^A-Za-z0-9._-]", "_", self.policy),
                                         canonical_suite(self.suite), short_hash(self.as_dict(), 8))

    def resolved_protocol(self, task_suite: str) -> tuple[int, int, int]:
        p = get_protocol(self.protocol)
        return (self.max_steps or p.limit(task_suite),
                p.wait_steps if self.wait_steps is None else self.wait_steps,
                self.replan_steps or p.replan_steps)
