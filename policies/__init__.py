"""Policy registry. Entries are lazy "module:attr" strings: registering imports nothing heavy."""

from __future__ import annotations

from typing import Any

from bench.errors import BenchError
from bench.registry import Registry

POLICIES = Registry("policy")
POLICIES.register("noop", "policies.builtin:NoopPolicy", help="holds still, gripper open")
POLICIES.register("random", "policies.builtin:RandomPolicy", help="seeded uniform random actions")


def policy_class(name: str):
    return POLICIES.get(name)


def make_policy(name: str, config: dict[str, Any] | None = None):
    cls = policy_class(name)
    try:
        return cls(**(config or {}))
    except TypeError as e:
        raise BenchError(f"Bad config for policy {name!r}: {e}") from None
    except ValueError as e:
        raise BenchError(f"Bad config for policy {name!r}: {e}") from None
