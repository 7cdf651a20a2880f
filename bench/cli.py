"""Thin argparse front: parse, build configs, call runner / report / list / serve / preview."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import sys

from bench.core.errors import BenchError
from bench.core.parsing import Parser, int_list, policy_config
from perturbations import parse_perturb
from bench.core.spec import short_hash


def policy_names_help() -> str:
    from policies import POLICIES

    return ", ".join(POLICIES.names())


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="bench", description="LIBERO / LIBERO-Plus benchmark harness")
    sub = ap.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("run", help="run a sweep (resumes an existing run dir)")
    r.add_argument("--policy", required=True, help=f"one of: {policy_names_help()}")
    r.add_argument("--suite", required=True, help="libero_spatial, libero_object, libero_goal, "
                   "libero_10 (libero_long), libero_90, libero_plus, libero_plus_sweep")
    r.add_argument("--seeds", type=int, default=1, help="number of seeds, from the protocol's "
                   "own (openpi: 7, 8, ...; fastwam: 42, 43, ...)")
    r.add_argument("--seed-list", help="explicit seeds, e.g. 42,43 (overrides --seeds)")
    r.add_argument("--tasks", help="task ids, e.g. 0,3 or 0-4 (libero_plus and "
                   "libero_plus_sweep: the base LIBERO tasks, 0-9 in each suite)")
    r.add_argument("--episodes-per-task", type=int, help="LIBERO suites: init states per task "
                   "(default 50, all of them)")
    r.add_argument("--protocol", help="openpi or fastwam (default: the policy's own)")
    r.add_argument("--max-steps", type=int)
    r.add_argument("--wait-steps", type=int)
    r.add_argument("--replan-steps", type=int)
    r.add_argument("--image-size", type=int)
    r.add_argument("--perturb", action="append", default=[], metavar="NAME:K=V,...")
    r.add_argument("--policy-arg", action="append", default=[], metavar="K=V")
    for flag in ("--checkpoint", "--stats", "--device", "--dtype", "--url"):
        r.add_argument(flag, help="passed to the policy")
    r.add_argument("--out", help="run dir (default results/<policy>_<suite>_<hash of the config>, "
                   "so the same command resumes the same dir)")
    r.add_argument("--workers", type=int, default=1)
    r.add_argument("--envs-per-worker", type=int, default=1)
    r.add_argument("--retries", type=int, default=2, help="retries of an infra error per episode")
    r.add_argument("--episode-timeout", type=float, default=3600.0, help="watchdog, seconds")
    r.add_argument("--retry-errors", action="store_true", help="rerun keys whose row is an error")
    r.add_argument("--video", action="store_true", help="one mp4 per episode")
    r.add_argument("--hard-reset", action="store_true", help="robosuite hard reset (slow)")
    r.add_argument("--shard", metavar="I/N", help="run shard I (0-based) of N of the same plan, "
                   "side by side with the other shards in one run dir")
    r.add_argument("--executor", choices=["local", "ray"], default="local")
    r.add_argument("--ray-address", help="ray://HOST:10001 or HOST:6379 of a running cluster")
    r.add_argument("--ray-policy-actors", type=int, default=0,
                   help="put the policy in N shared actors (one GPU each where available)")
    r.add_argument("--quiet", action="store_true")
    _add_liberoplus_args(r)

    rep = sub.add_parser("report", help="tables from one or more run dirs")
    rep.add_argument("paths", nargs="+")
    rep.add_argument("--format", choices=["md", "csv", "json"], default="md")
    rep.add_argument("--detail", action="store_true")
    rep.add_argument("--compare", nargs=2, metavar=("A", "B"))
    rep.add_argument("--reference", choices=["paper"])

    from bench.preview import register_cli as preview_cli
    from policies.serve import register_cli as serve_cli

    serve_cli(sub, COMMANDS)
    preview_cli(sub, COMMANDS)

    ls = sub.add_parser("list", help="list policies, suites, perturbations or a plan")
    ls.add_argument("--policies", action="store_true")
    ls.add_argument("--perturbations", action="store_true")
    ls.add_argument("--suite")
    ls.add_argument("--tasks", help="task ids, e.g. 0,3 or 0-4 (libero_plus: the base LIBERO "
                    "tasks whose variants are counted)")
    _add_liberoplus_args(ls)
    return ap


def _add_liberoplus_args(p) -> None:
    p.add_argument("--dimensions", help="libero_plus: comma-separated dimensions")
    p.add_argument("--task-suites", help="libero_plus: comma-separated LIBERO suites")
    p.add_argument("--difficulty", help="libero_plus: difficulty levels, e.g. 1-3 (needs --classification)")
    p.add_argument("--limit", type=int)
    p.add_argument("--sample", type=int, help="libero_plus: stratified seeded subset of N")
    p.add_argument("--classification", help="upstream task_classification.json")
    p.add_argument("--liberoplus-assets", help="dir of upstream LIBERO-Plus assets.zip content")
    p.add_argument("--prompt-source", choices=["clean", "official"], default="clean")
    p.add_argument("--levels", help="libero_plus_sweep: levels, e.g. 1-5")
    p.add_argument("--episodes-per-level", type=int, default=1)


#: which suites read each LIBERO-Plus option (any other suite refuses it)
PLUS_OPTIONS = {"dimensions": ("libero_plus", "libero_plus_sweep"),
                "task_suites": ("libero_plus", "libero_plus_sweep"),
                "difficulty": ("libero_plus",), "limit": ("libero_plus",),
                "sample": ("libero_plus",), "classification": ("libero_plus",),
                "liberoplus_assets": ("libero_plus",), "prompt_source": ("libero_plus",),
                "levels": ("libero_plus_sweep",), "episodes_per_level": ("libero_plus_sweep",)}
PLUS_DEFAULTS = {"prompt_source": "clean", "episodes_per_level": 1}


def liberoplus_extra(a, suite: str | None = None) -> dict:
    """The LIBERO-Plus options given; with ``suite``, one that suite does not read is an error."""
    out = {k: getattr(a, k) for k in PLUS_OPTIONS if getattr(a, k, None) not in (None, "clean")}
    for k in ("limit", "sample", "episodes_per_level"):
        if k in out and out[k] < 1:
            raise BenchError(f"--{k.replace('_', '-')} must be >= 1, got {out[k]}")
    if out.get("task_suites") and suite in ("libero_plus", "libero_plus_sweep"):
        # as --suite takes them (libero_long is libero_10), and only the four that LIBERO-Plus
        # perturbs. Every value accepted before this was already in this form, so no run's
        # config (and default --out) changes; the sweep keeps its names as given.
        from bench.core.vocab import PLUS_SUITES
        from bench.core.vocab import canonical_suite

        from bench.core.vocab import LIBERO_SUITES

        names = [canonical_suite(x.strip()) for x in out["task_suites"].split(",") if x.strip()]
        # libero_plus perturbs its four suites; the sweep runs its levels on any LIBERO suite
        allowed = PLUS_SUITES if suite == "libero_plus" else LIBERO_SUITES
        bad = [x for x in names if x not in allowed]
        if bad:
            raise BenchError(f"--task-suites: {', '.join(bad)} is not a "
                             f"{'LIBERO-Plus' if suite == 'libero_plus' else 'LIBERO'} suite; "
                             f"choose from {', '.join(allowed)}")
        if suite == "libero_plus":
            out["task_suites"] = ",".join(names)
    for k in ("dimensions", "task_suites"):
        names = [x.strip() for x in (out.get(k) or "").split(",") if x.strip()]
        dup = sorted({x for x in names if names.count(x) > 1})
        if dup:
            raise BenchError(f"--{k.replace('_', '-')} lists {', '.join(dup)} more than once")
    if suite is not None:
        for k, suites in PLUS_OPTIONS.items():
            if k in out and suite not in suites and out[k] != PLUS_DEFAULTS.get(k):
                raise BenchError(f"--{k.replace('_', '-')} applies to --suite "
                                 f"{' or '.join(suites)} only, not {suite}; drop it")
    if out.get("liberoplus_assets") and not os.path.isdir(
            os.path.expanduser(out["liberoplus_assets"])):
        # `list` never builds the scenes that read it, and `run` would find out mid-plan
        from bench.sim.liberoplus_assets import WHAT_DIR_IS

        raise BenchError(f"--liberoplus-assets {out['liberoplus_assets']}: not a directory; "
                         f"{WHAT_DIR_IS}")
    return out


def cmd_run(a) -> int:
    from bench.core.config import RunConfig
    from bench.execution.runner import ExecOptions, run
    from bench.core.vocab import canonical_suite, get_protocol
    from policies import policy_class

    pcls = policy_class(a.policy)
    protocol = get_protocol(a.protocol or pcls.protocol)
    if a.seed_list and a.seeds != 1:
        raise BenchError("give --seeds N or --seed-list S,S,..., not both (--seed-list sets the "
                         "seeds, so --seeds would be dropped)")
    seeds = int_list(a.seed_list, "--seed-list") if a.seed_list else tuple(
        protocol.seed + i for i in range(a.seeds))
    if a.seeds < 1:
        raise BenchError(f"--seeds must be >= 1, got {a.seeds}")
    if any(not 0 <= s < 2 ** 32 for s in seeds):  # what numpy's and MuJoCo's seeding take
        raise BenchError(f"seeds must be in 0..{2 ** 32 - 1}, got {', '.join(map(str, seeds))}"
                         + (" (from --seeds)" if not a.seed_list else ""))
    if a.workers < 1 or a.envs_per_worker < 1:
        raise BenchError(f"--workers and --envs-per-worker must be >= 1, got {a.workers} and "
                         f"{a.envs_per_worker}")
    if a.executor != "ray" and (a.ray_address or a.ray_policy_actors):
        raise BenchError("--ray-address and --ray-policy-actors need --executor ray; add it "
                         "(without it the run would start every worker on this machine)")
    if a.ray_policy_actors < 0:
        raise BenchError(f"--ray-policy-actors must be >= 0, got {a.ray_policy_actors}")
    if a.ray_policy_actors and a.workers > a.ray_policy_actors and not (
            getattr(pcls, "shareable", False) or getattr(pcls, "batched", False)):
        raise BenchError(
            f"--ray-policy-actors {a.ray_policy_actors} would share one {a.policy!r} among "
            f"several of the {a.workers} env actors, but it does not key its per-episode state "
            "by episode (it declares neither shareable nor batched), so interleaved episodes "
            f"would mix; pass --ray-policy-actors {a.workers} (one each) or leave it out")
    suite = canonical_suite(a.suite)
    known = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_long",
             "libero_90", "libero_plus", "libero_plus_sweep")
    if suite not in known:
        import difflib
        near = difflib.get_close_matches(a.suite, known, n=1)
        raise BenchError(f"--suite {a.suite!r} is not a suite" + (
            f" (did you mean {near[0]}?)" if near else "") + f"; choose from {', '.join(known)}")
    if a.episodes_per_task is not None and suite in ("libero_plus", "libero_plus_sweep"):
        raise BenchError(f"--episodes-per-task does not apply to {suite} (" + (
            "one episode per official variant, as upstream runs them; --sample or --limit "
            "select variants" if suite == "libero_plus" else "use --episodes-per-level") + ")")
    if a.retries < 0:
        raise BenchError(f"--retries must be >= 0, got {a.retries}")
    if not math.isfinite(a.episode_timeout) or a.episode_timeout <= 0:
        raise BenchError(f"--episode-timeout must be a finite number of seconds > 0, got "
                         f"{a.episode_timeout}")
    pconf = policy_config(pcls, a.policy, a.policy_arg, {
        f: getattr(a, f) for f in ("checkpoint", "stats", "device", "dtype", "url")})
    # A policy may map its own knobs (e.g. wait_steps=...) onto the protocol; flags win.
    ov = getattr(pcls, "protocol_overrides", lambda c: {})(pconf)
    cfg = RunConfig(
        policy=a.policy, suite=suite, seeds=seeds, policy_config=pconf,
        tasks=int_list(a.tasks, "--tasks") if a.tasks else None,
        episodes_per_task=50 if a.episodes_per_task is None else a.episodes_per_task,
        protocol=a.protocol or pcls.protocol,
        max_steps=a.max_steps,
        wait_steps=a.wait_steps if a.wait_steps is not None else ov.get("wait_steps"),
        replan_steps=a.replan_steps if a.replan_steps is not None else ov.get("replan_steps"),
        image_size=pcls.image_size if a.image_size is None else a.image_size,
        perturb=tuple(parse_perturb(p) for p in a.perturb),
        extra=liberoplus_extra(a, suite))
    # the default dir is named by the config, so running the same command again resumes it (and
    # --shard I/N processes started apart meet in one dir); another config gets another dir
    out = a.out or "results/{}_{}_{}".format(re.sub(r"[^A-Za-z0-9._-]", "_", a.policy),
                                              cfg.suite, short_hash(dataclasses.asdict(cfg), 8))
    shard = None
    if a.shard:
        try:
            i, n = (int(x) for x in a.shard.split("/"))
            assert 0 <= i < n
        except (ValueError, AssertionError):
            raise BenchError(f"--shard must be I/N with 0 <= I < N, got {a.shard!r}") from None
        shard = (i, n)
    opts = ExecOptions(out=out, shard=shard, workers=a.workers, retries=a.retries,
                       episode_timeout=a.episode_timeout, video=a.video,
                       retry_errors=a.retry_errors, hard_reset=a.hard_reset, command=tuple(sys.argv),
                       quiet=a.quiet, executor=a.executor, ray_address=a.ray_address,
                       ray_policy_actors=a.ray_policy_actors, envs_per_worker=a.envs_per_worker)
    summary = run(cfg, opts)  # it says "run dir: OUT" once a worker has loaded the policy
    print(summary.line(), file=sys.stderr)
    return 1 if summary.errors else 0


def cmd_report(a) -> int:
    from bench.reporting import report

    print(report.render(a.paths, fmt=a.format, detail=a.detail, compare=a.compare,
                        reference=a.reference))
    return 0


def cmd_list(a) -> int:
    from perturbations import PERTURBATIONS
    from policies import POLICIES

    plan_opts = [f"--{k.replace('_', '-')}" for k in ("tasks", *PLUS_OPTIONS)
                 if getattr(a, k, None) not in (None, PLUS_DEFAULTS.get(k))]
    if plan_opts and not a.suite:  # they choose a plan's episodes: without a suite, nothing
        raise BenchError(f"{', '.join(plan_opts)} select a suite's episodes: add --suite NAME "
                         "(bench list --suite libero_plus ...)")
    if a.policies or not (a.suite or a.perturbations):
        print("policies:")
        for n in POLICIES.names():
            print(f"  {n:18s} {POLICIES.help(n)}")
    if a.perturbations:
        print("perturbations:")
        for n in PERTURBATIONS.names():
            print(f"  {n:12s} keys: {', '.join(sorted(PERTURBATIONS.get(n).params_schema))}")
    if a.suite:
        from bench.reporting.listing import list_suite

        tasks = int_list(a.tasks, "--tasks") if a.tasks else None
        from bench.core.vocab import canonical_suite

        print(list_suite(a.suite, liberoplus_extra(a, canonical_suite(a.suite)), tasks))
    return 0


COMMANDS = {"run": cmd_run, "report": cmd_report, "list": cmd_list}


def _refuse_empty(parser: argparse.ArgumentParser, a) -> None:
    """An option given as "" (or blanks) is refused, never read as "not given": ``--tasks ""``
    would otherwise run every task, ``--out ""`` the default dir, ``--host ""`` every
    interface."""
    subs = next(x for x in parser._actions if isinstance(x, argparse._SubParsersAction))
    for act in subs.choices[a.cmd]._actions:
        v = getattr(a, act.dest, None)
        if v == act.default:
            continue
        if any(isinstance(x, str) and not x.strip() for x in (v if isinstance(v, list) else [v])):
            name = max(act.option_strings, key=len) if act.option_strings else act.dest
            raise BenchError(f"{name} is empty; give a value or leave it out")


def _negative_values(argv: list[str]) -> list[str]:
    """``--shard -1/2``: argparse reads a value starting with "-" as an option and says only
    "expected one argument"; joined as ``--shard=-1/2`` it reaches the check that says why."""
    out: list[str] = []
    for x in argv:
        if out and out[-1] == "--shard" and re.match(r"-\d", x):
            out[-1] = f"--shard={x}"
        else:
            out.append(x)
    return out


def main(argv=None) -> int:
    parser = build_parser()
    a = parser.parse_args(_negative_values(list(sys.argv[1:] if argv is None else argv)))
    try:
        _refuse_empty(parser, a)
        return COMMANDS[a.cmd](a)
    except BenchError as e:
        print(f"error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("interrupted: finished episodes are saved; run the same command to resume",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
