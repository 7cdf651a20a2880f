"""Running a plan with a live policy object (``bench.api.evaluate``): in the calling process, or
on spawned workers that each build their own from a picklable factory.

Non-obvious behaviours:
- ``InProcessExecutor`` runs the specs on one ``Worker`` in this process, with the given policy
  instance (a model in a training loop, on its GPU); the run dir, rows, retries and resume are
  the local executor's. There is no watchdog: an episode that hangs hangs the caller
  (``episode_timeout`` does not apply), and an exception in the policy is an error row, as in a
  worker. The policy is never closed: it is the caller's.
- ``FactoryExecutor`` is the local executor whose workers call the factory for their policy
  (``workers > 1``); the factory and what it returns must be picklable and importable by a
  spawned process (a module-level function or class, not one defined in a notebook).
- A plain callable ``obs -> chunk`` is a policy through ``CallablePolicy`` (a torch tensor it
  returns is moved to the CPU).
"""

from __future__ import annotations

import functools
import sys
from typing import TYPE_CHECKING, Callable

from bench.core.errors import BenchError, RunStopped
from bench.execution.base import Executor
from bench.execution.local import LocalExecutor
from policies.base import Policy

if TYPE_CHECKING:
    from bench.core.spec import EpisodeSpec


def callable_name(obj) -> str:
    """``module.qualname`` of a function, class or callable object (a partial: its function)."""
    fn = obj.func if isinstance(obj, functools.partial) else obj
    if not hasattr(fn, "__qualname__"):
        fn = type(fn)
    return f"{getattr(fn, '__module__', '?')}.{fn.__qualname__}"


class CallablePolicy(Policy):
    """A plain callable ``obs -> chunk`` (a [k, 7] array, a [7] action, or a tensor) as a
    policy; its ``protocol`` and ``image_size`` are the evaluation's."""

    name = "callable"

    def __init__(self, fn: Callable, protocol: str = "openpi", image_size: int = 256):
        super().__init__()
        self.fn = fn
        self.protocol, self.image_size = protocol, image_size

    def act(self, obs):
        out = self.fn(obs)
        if hasattr(out, "detach"):  # a torch tensor, maybe on a GPU, maybe with a graph
            out = out.detach().cpu().numpy()
        return out

    def metadata(self) -> dict:
        return {"name": self.name, "callable": callable_name(self.fn),
                "protocol": self.protocol, "image_size": self.image_size}


def as_policy(obj, protocol: str = "openpi", image_size: int = 256) -> Policy:
    """A Policy instance as it is, a callable as a ``CallablePolicy``."""
    if isinstance(obj, Policy):
        return obj
    if isinstance(obj, type) or not callable(obj):
        raise BenchError(f"policy requires a policies.base.Policy instance or a callable obs -> "
                         f"chunk, got {type(obj).__name__ if not isinstance(obj, type) else obj}")
    return CallablePolicy(obj, protocol, image_size)


class Built:
    """What a spawned worker calls for its policy: the user's factory, its result made a
    policy (``as_policy``). Picklable where the factory is."""

    def __init__(self, factory: Callable, protocol: str, image_size: int):
        self.factory, self.protocol, self.image_size = factory, protocol, image_size

    @property
    def batched(self) -> bool:
        """Whether the policy it builds declares ``batched`` (known for a class only)."""
        f = self.factory
        target = f.func if isinstance(f, functools.partial) else f
        return isinstance(target, type) and bool(getattr(target, "batched", False))

    def __call__(self) -> Policy:
        return as_policy(self.factory(), self.protocol, self.image_size)


class ClassRecord:
    """What the manifest records of a policy's class (module, name, declared protocol), for a
    live policy whose class the parent process does not know (a factory function's)."""

    def __init__(self, qualified: str, protocol: str):
        self.__module__, _, self.__name__ = qualified.rpartition(".")
        self.protocol = protocol


def _needs_argument(obj) -> bool:
    """Whether calling ``obj`` needs a positional argument (``obs``): a zero-argument factory
    does not; a callable taking ``*args`` (a torch module) is taken as ``obs -> chunk``."""
    import inspect

    try:
        params = inspect.signature(obj).parameters.values()
    except (TypeError, ValueError):  # a builtin without a signature: take it as obs -> chunk
        return True
    return any(p.kind is p.VAR_POSITIONAL or (
        p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) and p.default is p.empty)
        for p in params)


def live(obj, workers: int = 1, protocol: str | None = None, image_size: int | None = None,
         name: str | None = None) -> tuple[Live, str, dict, str, int]:
    """What ``bench.api.evaluate`` runs for ``obj``: a Policy instance or a callable ``obs ->
    chunk`` (one that needs an argument), in this process (``workers`` 1); or a zero-argument
    factory (a class, a partial of one, a callable that needs no argument), called in this
    process with ``workers`` 1 and in each spawned worker otherwise. Returns the Live, the
    run's policy name ("live:<ClassName>"), its policy config ({"name", "class"}), protocol and
    image size."""
    import pickle
    import re

    target = obj.func if isinstance(obj, functools.partial) else obj
    if isinstance(obj, Policy):
        kind, cls = "instance", type(obj)
    elif isinstance(target, type):
        kind, cls = "factory", (target if issubclass(target, Policy) else None)
    elif callable(obj):
        kind, cls = ("callable" if _needs_argument(obj) else "factory"), None
    else:
        raise BenchError(f"policy requires a policies.base.Policy instance, a callable obs -> "
                         f"chunk or a zero-argument factory, got {type(obj).__name__}")
    if workers > 1 and kind != "factory":
        raise BenchError(f"workers={workers} requires a picklable zero-argument factory that "
                         f"returns the policy (each worker process builds its own), got "
                         f"{'a ' + cls.__name__ + ' instance' if cls else callable_name(obj)}; "
                         "pass workers=1 to evaluate this object in this process")
    if cls is not None:
        protocol = protocol or cls.protocol
        image_size = image_size or cls.image_size
    protocol, image_size = protocol or "openpi", image_size or 256
    if kind == "instance":
        qual = f"{cls.__module__}.{cls.__qualname__}"
    else:
        qual = callable_name(obj)
    short = qual.rpartition(".")[2]
    if name is not None and (not isinstance(name, str) or not name.strip() or "\n" in name):
        raise BenchError(f"name requires a non-empty one-line str (e.g. name='ckpt-1000'), got "
                         f"{name!r}")
    label = "live:" + (re.sub(r"[^A-Za-z0-9_.-]", "", short) or "policy")
    config = {"name": name.strip() if name else short, "class": qual}
    if kind == "factory":
        built, rec = Built(obj, protocol, image_size), cls or ClassRecord(qual, protocol)
        if workers > 1:
            try:
                pickle.dumps(built)
            except Exception as e:
                raise BenchError(f"workers={workers} requires a picklable factory (a "
                                 f"module-level function or class), got {qual} "
                                 f"({type(e).__name__}: {e})") from None
        # the same config and manifest either way (the same run dir); built here only once
        # the run has something to run
        return (Live(factory=built, policy_class=rec, in_process=workers == 1), label, config,
                protocol, image_size)
    if kind == "instance":
        return Live(policy=obj), label, config, protocol, image_size
    return (Live(policy=CallablePolicy(obj, protocol, image_size),
                 policy_class=ClassRecord(qual, protocol)), label, config, protocol, image_size)


class Live:
    """A live policy for ``bench.execution.runner.run(cfg, opts, executor=Live(...))``: the
    class the manifest names, and the executor that runs it (``policy`` in this process, or a
    ``Built`` factory on spawned workers)."""

    def __init__(self, policy: Policy | None = None, factory: Built | None = None,
                 policy_class=None, in_process: bool = False):
        if (policy is None) == (factory is None):
            raise ValueError("Live takes a policy or a factory")
        self.policy, self.factory, self.in_process = policy, factory, in_process
        self.policy_class = policy_class or type(policy)

    def __call__(self, cfg, opts, rd, summary, backend) -> Executor:
        if self.policy is None and self.in_process:
            self.policy = self.factory()
        if self.policy is not None:
            return InProcessExecutor(cfg, opts, rd, summary, backend, policy=self.policy)
        return FactoryExecutor(cfg, opts, rd, summary, backend, factory=self.factory)


def _envs_per_worker(k: int, batched: bool, what: str) -> int:
    if k > 1 and not batched:
        print(f"warning: {what} does not accept a batch (it declares no batched = True); "
              "envs_per_worker falls back to 1", file=sys.stderr)
        return 1
    return max(1, k)


class InProcessExecutor(Executor):
    """The specs on one Worker in this process, with a live policy (module docstring)."""

    def __init__(self, cfg, opts, rd, summary, backend: str, policy: Policy):
        self.policy = policy  # before the base's __init__, which asks envs_per_worker
        super().__init__(cfg, opts, rd, summary, backend)

    def envs_per_worker(self) -> int:
        return _envs_per_worker(self.opts.envs_per_worker, bool(getattr(self.policy, "batched",
                                                                        False)), "the policy")

    def busy_scenes(self, w: dict) -> set:
        return set()

    def run(self, todo: list[EpisodeSpec]) -> None:
        from bench.core.provenance import policy_identity
        from bench.execution.worker import Worker
        from bench.sim.render import gl_info

        self.queue(todo)
        a = self.args
        worker = Worker(self.cfg.policy, self.cfg.policy_config, self.cfg.protocol,
                        a["video_dir"], a["hard_reset"], a["render_every_step"], wid=0,
                        policy=self.policy, traces_dir=a.get("traces_dir"),
                        record_dir=a.get("record_dir"))
        try:
            # what the local executor checks when a worker is ready: the renderer and policy
            self.rd.check_fingerprint_key("gl", gl_info(), "this process")
            try:
                ident = policy_identity(self.policy)
            except Exception as e:
                raise BenchError(f"could not describe the policy: {type(e).__name__}: {e}") \
                    from None
            self.rd.check_policy(ident)
            self.rd.announce()
            w, remaining = {"scene": None}, len(todo)
            while remaining:
                batch = self.take_batch(w)
                if not batch:
                    break
                held = {s.episode_key: s for s in batch}
                try:
                    for row in worker.iter_batch([(s, self.attempts[s.episode_key])
                                                  for s in batch]):
                        remaining -= self.record(held.pop(row["episode_key"]), row)
                except RunStopped as e:  # the rows so far stand; the run stops
                    raise BenchError(e.message) from None
        finally:
            for env in worker.envs.values():  # the scenes, not the caller's policy
                env.close()
            worker.envs.clear()


class FactoryExecutor(LocalExecutor):
    """The local executor whose spawned workers build their policy with ``factory()``."""

    def __init__(self, cfg, opts, rd, summary, backend: str, factory: Built):
        self.factory = factory  # before the base's __init__, which builds the worker args
        super().__init__(cfg, opts, rd, summary, backend)

    def worker_args(self) -> dict:
        return {**super().worker_args(), "policy_factory": self.factory}

    def envs_per_worker(self) -> int:
        return _envs_per_worker(self.opts.envs_per_worker, self.factory.batched,
                                "the factory's policy")
