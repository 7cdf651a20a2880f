"""RunConfig: everything that changes results (the manifest's ``config``)."""

from __future__ import annotations

import dataclasses
from typing import Any

from bench.core.errors import BenchError
from bench.core.vocab import get_protocol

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

