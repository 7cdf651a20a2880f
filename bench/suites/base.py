"""The suite contract: a registered plug-in owns its planning, its typed options, the report
table and columns its rows fill, and its full-protocol counts.

A new suite is one module with a ``Suite`` subclass and one ``SUITES.register`` line in
``bench/suites/__init__.py``; its options dataclass's fields become ``bench run`` / ``bench list``
flags (``--field-name``; ``metadata={"help": ...}``) and keys of a run file.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, ClassVar

from bench.core.errors import BenchError

if TYPE_CHECKING:
    from bench.core.spec import EpisodeSpec
    from bench.suites.config import RunConfig

#: what a 0.4.0 config recorded as its suite options when none was given (the sweep's default,
#: recorded for every suite): kept, so that run dirs and default dir names stay the same
LEGACY_EXTRA = {"episodes_per_level": 1}


@dataclasses.dataclass(frozen=True)
class SuiteOptions:
    """A suite's own options. ``as_extra`` is their manifest form (the config's ``extra``): a
    value that behaves as 0.4.0 did without it is left out, so older run dirs keep matching."""

    def as_extra(self) -> dict:
        return dict(LEGACY_EXTRA)

    @classmethod
    def from_extra(cls, extra: dict) -> SuiteOptions:
        return cls()

    @classmethod
    def flags(cls) -> list[dataclasses.Field]:
        return list(dataclasses.fields(cls))


class Suite:
    """One suite: what ``bench run --suite NAME`` plans and how its rows are reported."""

    name: ClassVar[str]
    options_type: ClassVar[type[SuiteOptions]] = SuiteOptions
    #: the report table its rows go to, and the column a row fills there (a function of the row)
    table: ClassVar[str]
    #: whether --episodes-per-task and --perturb apply (LIBERO suites), else their own options
    takes_episodes_per_task: ClassVar[bool] = False
    takes_perturb: ClassVar[bool] = False

    def __init__(self, name: str):
        self.name = name

    def plan(self, cfg: RunConfig) -> list[EpisodeSpec]:
        raise NotImplementedError

    def describe(self, cfg: RunConfig) -> str:
        """``bench list --suite NAME``: what the plan holds, without running it."""
        raise NotImplementedError

    def full_counts(self) -> dict[str, int]:
        """Episodes per seed of the whole protocol, per report column of this suite."""
        return {}

    def options(self, given: dict | None = None) -> SuiteOptions:
        """The typed options from keyword values (None or absent: the default)."""
        given = {k: v for k, v in (given or {}).items() if v is not None}
        names = {f.name for f in self.options_type.flags()}
        bad = sorted(set(given) - names)
        if bad:
            raise BenchError(f"suite {self.name} takes no option {bad[0]!r}; it takes "
                             + (", ".join(sorted(names)) or "none"))
        return self.options_type(**given)

    def __repr__(self) -> str:
        return f"<suite {self.name}>"
