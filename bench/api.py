"""The library API: ``config``, ``plan``, ``run``, ``report`` and ``describe``. Every check of
what a caller asks for lives here; ``bench`` (the CLI) only parses flags and calls these, so a
Python caller gets the same one-line errors (``BenchError``) as a shell user.

    from bench import api

    specs = api.plan("scripted", "libero_spatial", tasks=[0], episodes_per_task=2)
    summary = api.run("scripted", "libero_spatial", tasks=[0], episodes_per_task=2,
                      out="results/quick")
    print(api.report(["results/quick"]))

LIBERO-Plus options are keywords of the suite's options dataclass (``dimensions``,
``task_suites``, ``sample``, ``prompt_source``, ...; ``bench list --suite libero_plus`` and
docs/api.md list them); one that the chosen suite does not take is refused, naming the suites
that do.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from typing import TYPE_CHECKING, Any, Sequence

from bench.core.errors import BenchError
from bench.core.parsing import int_list
from bench.core.parsing import policy_config as parse_policy_config
from bench.core.vocab import canonical_suite, get_protocol
from bench.suites import SUITES, get_suite, names
from bench.suites import plan as plan_specs
from bench.suites.config import RunConfig

if TYPE_CHECKING:
    from bench.core.spec import EpisodeSpec
    from bench.execution.runner import Summary

#: policy keyword arguments that have a flag of their own (``--checkpoint PATH`` ...)
POLICY_FLAGS = ("checkpoint", "stats", "device", "dtype", "url", "api_key_file")


def option_owners() -> dict[str, list[str]]:
    """Every suite option name, and the suites that take it."""
    out: dict[str, list[str]] = {}
    for name in SUITES.names():
        for f in get_suite(name).options_type.flags():
            out.setdefault(f.name, []).append(name)
    return out


def suite_options(suite: str, given: dict[str, Any]):
    """The suite's typed options from keyword values; one it does not take is refused (a value
    equal to the owning suites' default is let through, as a run file's full key set)."""
    s = get_suite(suite)
    mine = {f.name: f for f in s.options_type.flags()}
    owners = option_owners()
    for k, v in given.items():
        if k not in owners:
            raise BenchError(f"unknown suite option {k!r}; the suites take "
                             + ", ".join(sorted(owners)))
        if k not in mine and v is not None and not _is_default(k, v, owners[k]):
            raise BenchError(f"--{k.replace('_', '-')} applies to --suite "
                             f"{' or '.join(owners[k])} only, not {s.name}; drop it")
    return s.options({k: v for k, v in given.items() if k in mine})


def _is_default(key: str, value, suites: list[str]) -> bool:
    for name in suites:
        f = next(f for f in get_suite(name).options_type.flags() if f.name == key)
        if f.default is not dataclasses.MISSING and f.default == value:
            return True
    return False


def check_suite(suite: str) -> str:
    name = canonical_suite(suite)
    known = names()
    if name not in SUITES:
        near = difflib.get_close_matches(suite, known, n=1)
        raise BenchError(f"--suite {suite!r} is not a suite" + (
            f" (did you mean {near[0]}?)" if near else "") + f"; choose from {', '.join(known)}")
    return name


def _tasks(tasks) -> tuple[int, ...] | None:
    if tasks is None:
        return None
    if isinstance(tasks, str):
        return int_list(tasks, "--tasks")
    return tuple(int(t) for t in tasks)


def _seeds(protocol_seed: int, seeds: int, seed_list) -> tuple[int, ...]:
    if seed_list is not None and seeds != 1:
        raise BenchError("give --seeds N or --seed-list S,S,..., not both (--seed-list sets the "
                         "seeds, so --seeds would be dropped)")
    if seed_list is not None:
        out = int_list(seed_list, "--seed-list") if isinstance(seed_list, str) else tuple(
            int(s) for s in seed_list)
    else:
        out = tuple(protocol_seed + i for i in range(seeds))
    if seeds < 1:
        raise BenchError(f"--seeds must be >= 1, got {seeds}")
    if any(not 0 <= s < 2 ** 32 for s in out):  # what numpy's and MuJoCo's seeding take
        raise BenchError(f"seeds must be in 0..{2 ** 32 - 1}, got {', '.join(map(str, out))}"
                         + (" (from --seeds)" if seed_list is None else ""))
    return out


def config(policy: str, suite: str, *, seeds: int = 1, seed_list: Sequence[int] | str | None = None,
           tasks: Sequence[int] | str | None = None, episodes_per_task: int | None = None,
           protocol: str | None = None, max_steps: int | None = None,
           wait_steps: int | None = None, replan_steps: int | None = None,
           image_size: int | None = None, perturb: Sequence[str | tuple] = (),
           policy_args: Sequence[str] = (), policy_config: dict | None = None,
           **options) -> RunConfig:
    """The run's config, every value checked. ``policy_args`` are ``K=V`` strings (as
    ``--policy-arg``); ``policy_config`` a dict of the same; ``checkpoint``, ``stats``,
    ``device``, ``dtype`` and ``url`` may be given as keywords; other keywords are the suite's
    options. ``perturb`` takes ``"name:k=v,..."`` strings or ``(name, params)`` pairs."""
    from perturbations import parse_perturb
    from policies import policy_class

    flags = {k: options.pop(k) for k in POLICY_FLAGS if k in options}
    pcls = policy_class(policy)
    proto = get_protocol(protocol or pcls.protocol)
    seed_tuple = _seeds(proto.seed, seeds, seed_list)
    name = check_suite(suite)
    s = get_suite(name)
    if episodes_per_task is not None and not s.takes_episodes_per_task:
        raise BenchError(f"--episodes-per-task does not apply to {name} (" + (
            "one episode per official variant, as upstream runs them; --sample or --limit "
            "select variants" if name == "libero_plus" else "use --episodes-per-level") + ")")
    pconf = parse_policy_config(pcls, policy, list(policy_args), {**(policy_config or {}), **flags})
    # a policy may map its own knobs (e.g. wait_steps=...) onto the protocol; flags win
    ov = getattr(pcls, "protocol_overrides", lambda c: {})(pconf)
    perts = tuple(parse_perturb(p) if isinstance(p, str) else (p[0], dict(p[1]))
                  for p in perturb)
    tasks_t = _tasks(tasks)
    opts = suite_options(name, options)
    return RunConfig(
        policy=policy, suite=name, seeds=seed_tuple, policy_config=pconf, tasks=tasks_t,
        episodes_per_task=50 if episodes_per_task is None else episodes_per_task,
        protocol=protocol or pcls.protocol, max_steps=max_steps,
        wait_steps=wait_steps if wait_steps is not None else ov.get("wait_steps"),
        replan_steps=replan_steps if replan_steps is not None else ov.get("replan_steps"),
        image_size=pcls.image_size if image_size is None else image_size,
        perturb=perts, options=opts)


def plan(policy: str, suite: str, **kw) -> list[EpisodeSpec]:
    """The episode specs ``run`` would run (``config``'s keywords)."""
    return plan_specs(config(policy, suite, **kw))


@dataclasses.dataclass(frozen=True)
class Execution:
    """How to run (not what): never part of the config, free to change on resume."""

    out: str | None = None
    workers: int = 1
    envs_per_worker: int = 1
    retries: int = 2
    episode_timeout: float = 3600.0
    retry_errors: bool = False
    video: bool = False
    no_traces: bool = False
    record: str | None = None
    hard_reset: bool = False
    shard: str | tuple[int, int] | None = None
    executor: str = "local"
    ray_address: str | None = None
    ray_policy_actors: int = 0
    quiet: bool = False
    command: tuple = ()
    #: the run's flags as a run file (recorded in the manifest, so the run can be made again)
    run_file: dict | None = None


EXECUTION_KEYS = tuple(f.name for f in dataclasses.fields(Execution))


def _shard(shard) -> tuple[int, int] | None:
    if shard is None:
        return None
    if isinstance(shard, tuple):
        i, n = shard
    else:
        try:
            i, n = (int(x) for x in str(shard).split("/"))
        except ValueError:
            raise BenchError(f"--shard must be I/N with 0 <= I < N, got {shard!r}") from None
    if not 0 <= i < n:
        raise BenchError(f"--shard must be I/N with 0 <= I < N, got {shard!r}")
    return i, n


def check_execution(e: Execution, policy: str) -> None:
    from policies import policy_class

    if e.workers < 1 or e.envs_per_worker < 1:
        raise BenchError(f"--workers and --envs-per-worker must be >= 1, got {e.workers} and "
                         f"{e.envs_per_worker}")
    if e.executor not in ("local", "ray"):
        raise BenchError(f"--executor must be local or ray, got {e.executor!r}")
    if e.executor != "ray" and (e.ray_address or e.ray_policy_actors):
        raise BenchError("--ray-address and --ray-policy-actors need --executor ray; add it "
                         "(without it the run would start every worker on this machine)")
    if e.ray_policy_actors < 0:
        raise BenchError(f"--ray-policy-actors must be >= 0, got {e.ray_policy_actors}")
    pcls = policy_class(policy)
    if e.ray_policy_actors and e.workers > e.ray_policy_actors and not (
            getattr(pcls, "shareable", False) or getattr(pcls, "batched", False)):
        raise BenchError(
            f"--ray-policy-actors {e.ray_policy_actors} would share one {policy!r} among "
            f"several of the {e.workers} env actors, but it does not key its per-episode state "
            "by episode (it declares neither shareable nor batched), so interleaved episodes "
            f"would mix; pass --ray-policy-actors {e.workers} (one each) or leave it out")
    if e.retries < 0:
        raise BenchError(f"--retries must be >= 0, got {e.retries}")
    if not math.isfinite(e.episode_timeout) or e.episode_timeout <= 0:
        raise BenchError(f"--episode-timeout must be a finite number of seconds > 0, got "
                         f"{e.episode_timeout}")
    if e.out is not None and not str(e.out).strip():
        raise BenchError("--out is empty; give a value or leave it out")


def split_kwargs(kw: dict) -> tuple[Execution, dict]:
    """``run``'s keywords: how to run (Execution's fields), and what (``config``'s)."""
    how = {k: kw.pop(k) for k in EXECUTION_KEYS if k in kw}
    return Execution(**how), kw


def run(policy: str, suite: str, **kw) -> Summary:
    """Plan, open or resume the run dir, run what is not finished; ``Execution``'s fields
    (``out``, ``workers``, ...) and ``config``'s keywords. It prints "run dir: OUT" once a
    worker has loaded the policy."""
    how, what = split_kwargs(dict(kw))
    cfg = config(policy, suite, **what)
    check_execution(how, policy)
    if how.run_file is None:
        how = dataclasses.replace(how, run_file=as_run_file(policy, suite, what, how))
    return run_config(cfg, how)


def as_run_file(policy: str, suite: str, what: dict, how: Execution) -> dict | None:
    """A Python call's keywords as the run file of the same run (``bench run --config``), or
    None where a value has no flag form (a dict of policy arguments, perturbation pairs)."""
    out = {"policy": policy, "suite": suite}
    flags = {**what, **{k: getattr(how, k) for k in EXECUTION_KEYS
                        if k not in ("command", "run_file")
                        and getattr(how, k) != getattr(Execution, k, None)}}
    for k, v in flags.items():
        if v is None or v == () or v == []:
            continue
        if k == "policy_args":
            k = "policy_arg"
        if k == "shard" and isinstance(v, tuple):
            v = f"{v[0]}/{v[1]}"
        if isinstance(v, tuple):
            v = list(v)
        if isinstance(v, list):
            if not all(isinstance(x, (str, int)) for x in v):
                return None
            v = v if k in ("perturb", "policy_arg") else ",".join(map(str, v))
        elif not isinstance(v, (str, int, float, bool)):
            return None
        out[k] = v
    return out


def run_config(cfg: RunConfig, how: Execution) -> Summary:
    from bench.execution.runner import ExecOptions
    from bench.execution.runner import run as execute

    shard = _shard(how.shard)
    opts = ExecOptions(out=how.out or cfg.default_out(), shard=shard, workers=how.workers,
                       retries=how.retries, episode_timeout=how.episode_timeout, video=how.video,
                       retry_errors=how.retry_errors, hard_reset=how.hard_reset,
                       command=tuple(how.command), quiet=how.quiet, executor=how.executor,
                       ray_address=how.ray_address, ray_policy_actors=how.ray_policy_actors,
                       envs_per_worker=how.envs_per_worker, run_file=how.run_file,
                       traces=not how.no_traces, record=how.record)
    return execute(cfg, opts)


def describe(suite: str, tasks: Sequence[int] | str | None = None, **options) -> str:
    """``bench list --suite NAME``: what the suite's plan holds, without running it."""
    name = check_suite(suite)
    cfg = RunConfig(policy="noop", suite=name, tasks=_tasks(tasks),
                    options=suite_options(name, options))
    return get_suite(name).describe(cfg)


def report(paths: Sequence[str], fmt: str = "md", detail: bool = False,
           compare: Sequence[str] | None = None, reference: str | None = None,
           by: str | None = None, failures: bool = False, html: str | None = None) -> str:
    """The report of one or more run dirs (or folders of them) as md, csv or json. ``by``
    ("task" or "variant") adds each group's rate, n and Wilson 95% interval; ``failures`` the
    failure breakdown (json always has it); ``html`` also writes the whole report as one
    self-contained page to that file (.html), replacing only a page already there."""
    import os
    from pathlib import Path

    from bench.reporting.aggregate import BY
    from bench.reporting.render import render

    if not paths:
        raise BenchError("paths is empty; give one or more run dirs")
    if by is not None and by not in BY:
        raise BenchError(f"--by must be one of {', '.join(BY)}, got {by!r}")
    if html is not None:
        page = Path(html)
        if not str(html).strip():
            raise BenchError("--html is empty; give a file name (report.html) or leave it out")
        if page.is_dir():
            raise BenchError(f"--html {page} is a folder; name the page's file, e.g. "
                             f"{page / 'report.html'}")
        if page.suffix.lower() not in (".html", ".htm"):
            raise BenchError(f"--html {page} does not end in .html; name the page's file, e.g. "
                             "report.html (the page never replaces a file of another kind)")
        if page.exists() and not page.is_file():
            raise BenchError(f"--html {page} exists and is not a file; name another")
        folder = page.parent
        if not folder.is_dir():
            raise BenchError(f"--html {page}: the folder {folder} does not exist; create it "
                             "first or name a file in a folder that does")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise BenchError(f"--html {page}: the folder {folder} cannot be written; name a "
                             "file in a folder you can write")
    return render(list(paths), fmt=fmt, detail=detail, compare=compare, reference=reference,
                  by=by, failures=failures, html=html)


def evaluate(policy, suite: str = "libero_spatial", *, name: str | None = None,
             seeds: int | Sequence[int] = 1, out: str | None = None, workers: int = 1,
             protocol: str | None = None, image_size: int | None = None, **options) -> list[dict]:
    """Evaluate a live policy: a ``policies.base.Policy`` instance or a plain callable ``obs ->
    chunk``, in this process; or, with ``workers`` > 1, a picklable zero-argument factory that
    each spawned worker calls for its own (a zero-argument factory also runs with ``workers``
    1, built here). It writes the run dir and rows ``bench run`` writes (a second call into
    the same ``out`` resumes: it runs nothing finished) and returns the report's records, as
    ``bench report --format json`` gives them for ``out``.

    The run's policy is "live:<ClassName>" (or the callable's name), its config
    ``{"name": name, "class": "module.QualName"}``: give each checkpoint its own ``name``
    (``name="ckpt-1000"``): it is in every episode key and the default run dir's name, so two
    checkpoints' rows never mix; the policy's ``metadata()`` goes to the run dir's policy.json.
    ``seeds``: a count from the protocol's first seed (as ``--seeds``) or a list of seeds (as
    ``--seed-list``). ``protocol`` and ``image_size`` default to the policy's own (openpi and
    256 for a callable). Other keywords are ``run``'s (``tasks``, ``episodes_per_task``,
    ``max_steps``, ``wait_steps``, ``replan_steps``, ``perturb``, the suite's options;
    ``envs_per_worker``, ``retries``, ``retry_errors``, ``video``, ``hard_reset``, ``shard``,
    ``quiet``, ...); not a registered policy's options, nor Ray. docs/evaluate.md has a
    training-loop example."""
    import json

    from bench.execution.inprocess import live
    from bench.execution.runner import ExecOptions
    from bench.execution.runner import run as execute

    fixed = sorted(k for k in ("policy_args", "policy_config", *POLICY_FLAGS) if k in options)
    if fixed:
        raise BenchError(f"evaluate takes a live policy, configured before it is passed; got "
                         f"{fixed[0]}= (a registered policy's option: use run() for those)")
    if isinstance(seeds, (list, tuple)):
        if options.get("seed_list") is not None:
            raise BenchError("give seeds=[...] or seed_list=[...], not both")
        options["seed_list"], seeds = seeds, 1
    if isinstance(workers, bool) or not isinstance(workers, int):
        raise BenchError(f"workers requires an int >= 1, got {workers!r}")
    how, what = split_kwargs({**options, "out": out, "workers": workers})
    if how.executor != "local" or how.ray_address or how.ray_policy_actors:
        raise BenchError("evaluate runs on this machine (in this process, or spawned workers "
                         "with a factory); executor='ray' takes a registered policy: use run()")
    check_execution(how, "noop")  # the checks every run makes of workers, retries, ...
    runner, label, pconf, protocol, image_size = live(policy, workers, protocol, image_size, name)
    # config()'s checks and defaults for everything but the policy, which it cannot load
    cfg = dataclasses.replace(config("noop", suite, seeds=seeds, protocol=protocol,
                                     image_size=image_size, **what),
                              policy=label, policy_config=pconf)
    dest = how.out or cfg.default_out()
    # run_config's options, less what a live policy has no use for (a command, a run file)
    opts = ExecOptions(out=dest, shard=_shard(how.shard), workers=how.workers,
                       retries=how.retries, episode_timeout=how.episode_timeout,
                       video=how.video, retry_errors=how.retry_errors,
                       hard_reset=how.hard_reset, quiet=how.quiet,
                       envs_per_worker=how.envs_per_worker, traces=not how.no_traces,
                       record=how.record)
    execute(cfg, opts, executor=runner)
    return json.loads(report([dest], fmt="json"))
