"""Policy registry. Entries are lazy "module:attr" strings: registering imports nothing heavy."""

from __future__ import annotations

from typing import Any

from bench.core.errors import BenchError
from bench.core.registry import Registry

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

        from policies.base import Policy

        module, _, attr = name.partition(":")
        try:
            cls = getattr(importlib.import_module(module), attr)
        except Exception as e:  # ImportError, AttributeError, or whatever the module raised
            raise BenchError(f"Cannot load policy {name!r}: {type(e).__name__}: {e}. Give a "
                             f"registered name ({', '.join(POLICIES.names())}) or an importable "
                             "module:Class") from None
        if not (isinstance(cls, type) and issubclass(cls, Policy)):
            raise BenchError(f"{name!r} is not a policy (a subclass of policies.base.Policy); "
                             "give a registered name or a module:Class that subclasses it")
        return cls
    return POLICIES.get(name)


def make_policy(name: str, config: dict[str, Any] | None = None):
    cls = policy_class(name)
    try:
        return cls(**(config or {}))
    except TypeError as e:
        raise BenchError(f"Bad config for policy {name!r}: {e}") from None
    except ValueError as e:
        raise BenchError(f"Bad config for policy {name!r}: {e}") from None
