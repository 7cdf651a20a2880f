"""Policy registry. Entries are lazy "module:attr" strings: registering imports nothing heavy."""

from __future__ import annotations

from typing import Any

from bench.errors import BenchError
from bench.registry import Registry

POLICIES = Registry("policy")
POLICIES.register("noop", "policies.builtin:NoopPolicy", help="holds still, gripper open")
POLICIES.register("random", "policies.builtin:RandomPolicy", help="seeded uniform random actions")
POLICIES.register("scripted", "policies.scripted:ScriptedPolicy",
                  help="privileged-state scripted pick-and-place baseline (on/in goals)")
POLICIES.register("fastwam", "policies.fastwam:FastWAMPolicy",
                  help="Fast-WAM (yuanty/fastwam libero_uncond_2cam224.pt), fastwam protocol")
POLICIES.register("fastwam_joint", "policies.fastwam:FastWAMJointPolicy",
                  help="Fast-WAM-Joint (9-frame video rollout; bring --checkpoint)")
POLICIES.register("dreamwam", "policies.dreamwam:DreamWAMPolicy",
                  help="DreamWAM (hustvl/DreamWAM dreamwam_joint.pt), fastwam protocol")
POLICIES.register("dreamwam_uncond", "policies.dreamwam:DreamWAMUncondPolicy",
                  help="DreamWAM-uncond (hustvl/DreamWAM dreamwam_uncond.pt), no video rollout")
POLICIES.register("remote", "policies.remote:RemotePolicy",
                  help="any openpi websocket server: --url ws://HOST:PORT")


def policy_class(name: str):
    """A registered name, or "package.module:Class" for a policy that is not registered."""
    if ":" in name and name not in POLICIES:
        import importlib

        module, _, attr = name.partition(":")
        try:
            return getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as e:
            raise BenchError(f"Cannot load policy {name!r}: {e}. Give a registered name "
                             f"({', '.join(POLICIES.names())}) or an importable module:Class") from None
    return POLICIES.get(name)


def make_policy(name: str, config: dict[str, Any] | None = None):
    cls = policy_class(name)
    try:
        return cls(**(config or {}))
    except TypeError as e:
        raise BenchError(f"Bad config for policy {name!r}: {e}") from None
    except ValueError as e:
        raise BenchError(f"Bad config for policy {name!r}: {e}") from None
