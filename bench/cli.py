"""``bench``: parse flags (and run files), call bench.api, print one-line errors."""

from __future__ import annotations

import argparse
import re
import sys

from bench.api import POLICY_FLAGS
from bench.core.errors import BenchError
from bench.core.parsing import Parser


def policy_names_help() -> str:
    from policies import POLICIES

    return ", ".join(POLICIES.names())




def build_parser() -> argparse.ArgumentParser:
    from bench.suites import names as suite_names

    ap = Parser(prog="bench", description="LIBERO / LIBERO-Plus benchmark harness")
    sub = ap.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("run", help="run a sweep (resumes an existing run dir)")
    r.add_argument("--config", metavar="FILE.toml", help="a run file: its keys are this "
                   "command's flags (policy = \"scripted\", tasks = \"0-4\", ...); a flag given "
                   "here wins over the file; a run dir's manifest.json works too")
    r.add_argument("--print-config", action="store_true", help="print the resolved run file "
                   "(the file and the flags merged) and exit without running")
    r.add_argument("--policy", help=f"one of: {policy_names_help()} (required)")
    r.add_argument("--suite", help=", ".join(suite_names()) + " (required)")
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
    for flag in POLICY_FLAGS:
        r.add_argument(f"--{flag.replace('_', '-')}", help="passed to the policy" + (
            " (remote: a file holding the server's API key; the key is never recorded, "
            "$BENCH_API_KEY works too)" if flag == "api_key_file" else ""))
    r.add_argument("--out", help="run dir (default results/<policy>_<suite>_<hash of the config>, "
                   "so the same command resumes the same dir)")
    r.add_argument("--workers", type=int, default=1)
    r.add_argument("--envs-per-worker", type=int, default=1)
    r.add_argument("--retries", type=int, default=2, help="retries of an infra error per episode")
    r.add_argument("--episode-timeout", type=float, default=3600.0, help="watchdog, seconds")
    r.add_argument("--retry-errors", action="store_true", help="rerun keys whose row is an error")
    r.add_argument("--video", action="store_true", help="one mp4 per episode")
    r.add_argument("--no-traces", action="store_true", help="write no per-step trace "
                   "(traces/<episode_key>.npz, written by default; docs/traces.md)")
    r.add_argument("--record", choices=["rerun"], help="rerun: one rerun recording per "
                   "episode, recordings/<episode_key>.rrd (open them with bench view)")
    r.add_argument("--hard-reset", action="store_true", help="robosuite hard reset (slow)")
    r.add_argument("--shard", metavar="I/N", help="run shard I (0-based) of N of the same plan, "
                   "side by side with the other shards in one run dir")
    r.add_argument("--executor", choices=["local", "ray"], default="local")
    r.add_argument("--ray-address", help="ray://HOST:10001 or HOST:6379 of a running cluster")
    r.add_argument("--ray-policy-actors", type=int, default=0,
                   help="put the policy in N shared actors (one GPU each where available)")
    r.add_argument("--quiet", action="store_true")
    add_suite_options(r)

    rep = sub.add_parser("report", help="tables from one or more run dirs")
    rep.add_argument("paths", nargs="+")
    rep.add_argument("--format", choices=["md", "csv", "json"], default="md")
    rep.add_argument("--detail", action="store_true")
    rep.add_argument("--compare", nargs=2, metavar=("A", "B"))
    rep.add_argument("--reference", choices=["paper"])
    rep.add_argument("--by", choices=["task", "variant"], help="also each task's (suite, task id "
                     "and name, per dimension) or each variant's (an official LIBERO-Plus "
                     "variant, a sweep's dimension and level) rate, n and Wilson 95%% interval")
    rep.add_argument("--failures", action="store_true", help="also how the failed episodes "
                     "ended (end reason) and how much of their goal held, per LIBERO suite or "
                     "dimension (json and --html have it always)")
    rep.add_argument("--html", metavar="FILE.html", help="also write the report as one "
                     "self-contained page: tables, charts, failure breakdown, episode gallery")

    from bench.preview import register_cli as preview_cli
    from bench.view import register_cli as view_cli
    from policies.serve import register_cli as serve_cli

    serve_cli(sub, COMMANDS)
    preview_cli(sub, COMMANDS)
    view_cli(sub, COMMANDS)

    ls = sub.add_parser("list", help="list policies, suites, perturbations or a plan")
    ls.add_argument("--policies", action="store_true")
    ls.add_argument("--perturbations", action="store_true")
    ls.add_argument("--suite")
    ls.add_argument("--tasks", help="task ids, e.g. 0,3 or 0-4 (libero_plus: the base LIBERO "
                    "tasks whose variants are counted)")
    add_suite_options(ls)
    return ap


def suite_option_fields() -> dict:
    """Each suite option once (the first suite's field), from the registered suites' options
    dataclasses: a new suite's options become flags with no change here."""
    from bench.suites import SUITES, get_suite

    out = {}
    for name in SUITES.names():
        for f in get_suite(name).options_type.flags():
            out.setdefault(f.name, f)
    return out


def add_suite_options(p) -> None:
    for name, f in suite_option_fields().items():
        kind = {"int": int, "int | None": int}.get(str(f.type), str)
        p.add_argument(f"--{name.replace('_', '-')}", type=kind, default=None,
                       choices=f.metadata.get("choices"), help=f.metadata.get("help"))


def suite_values(a) -> dict:
    return {k: getattr(a, k) for k in suite_option_fields() if getattr(a, k, None) is not None}


def run_kwargs(a) -> dict:
    """bench.api.run's keywords from the parsed flags."""
    kw = {k: getattr(a, k) for k in (
        "seeds", "seed_list", "tasks", "episodes_per_task", "protocol", "max_steps",
        "wait_steps", "replan_steps", "image_size", "perturb", "out", "workers",
        "envs_per_worker", "retries", "episode_timeout", "retry_errors", "video", "no_traces",
        "record", "hard_reset",
        "shard", "executor", "ray_address", "ray_policy_actors", "quiet")}
    kw["policy_args"] = a.policy_arg
    kw.update({f: getattr(a, f) for f in POLICY_FLAGS
               if getattr(a, f) is not None and getattr(a, f) != ""})
    kw.update(suite_values(a))
    return kw


def cmd_run(a) -> int:
    from bench import api

    summary = api.run(a.policy, a.suite, command=redacted(sys.argv), run_file=a.run_file,
                      **run_kwargs(a))
    print(summary.line(), file=sys.stderr)  # "run dir: OUT" was said once a worker loaded
    return 1 if summary.errors else 0


#: what a recorded command never keeps: a key given where it should not be (the remote policy
#: refuses a literal api_key=, so this is a backstop)
SECRET = re.compile(r"((?:^|,)\s*api_key\s*=)[^,]*")


def redacted(argv: list[str]) -> tuple[str, ...]:
    out, hide = [], False
    for x in argv:
        if hide:
            out.append("<redacted>")
        elif x.startswith("--api-key="):
            out.append("--api-key=<redacted>")
        else:
            out.append(SECRET.sub(r"\1<redacted>", x))
        hide = x == "--api-key"
    return tuple(out)


def cmd_report(a) -> int:
    from bench import api

    print(api.report(a.paths, fmt=a.format, detail=a.detail, compare=a.compare,
                     reference=a.reference, by=a.by, failures=a.failures, html=a.html))
    if a.html:
        print(f"html report: {a.html}", file=sys.stderr)
    return 0


def cmd_list(a) -> int:
    from bench import api

    given = suite_values(a)
    plan_opts = [f"--{k.replace('_', '-')}" for k in ("tasks", *given) if getattr(a, k, None)
                 is not None]
    if plan_opts and not a.suite:  # they choose a plan's episodes: without a suite, nothing
        raise BenchError(f"{', '.join(plan_opts)} select a suite's episodes: add --suite NAME "
                         "(bench list --suite libero_plus ...)")
    if a.policies or not (a.suite or a.perturbations):
        from policies import POLICIES

        print("policies:")
        for n in POLICIES.names():
            print(f"  {n:18s} {POLICIES.help(n)}")
    if a.perturbations:
        from perturbations import PERTURBATIONS

        print("perturbations:")
        for n in PERTURBATIONS.names():
            print(f"  {n:12s} keys: {', '.join(sorted(PERTURBATIONS.get(n).params_schema))}")
    if a.suite:
        print(api.describe(a.suite, a.tasks, **given))
    return 0


COMMANDS = {"run": cmd_run, "report": cmd_report, "list": cmd_list}


def _refuse_empty(parser: argparse.ArgumentParser, a) -> None:
    """An option given as "" (or blanks) is refused, never read as "not given": ``--tasks ""``
    would otherwise run every task, ``--out ""`` the default dir, ``--host ""`` every
    interface."""
    for act in _subparser(parser, a.cmd)._actions:
        v = getattr(a, act.dest, None)
        if v == act.default:
            continue
        if any(isinstance(x, str) and not x.strip() for x in (v if isinstance(v, list) else [v])):
            name = max(act.option_strings, key=len) if act.option_strings else act.dest
            raise BenchError(f"{name} is empty; give a value or leave it out")


def _subparser(parser: argparse.ArgumentParser, cmd: str) -> argparse.ArgumentParser:
    subs = next(x for x in parser._actions if isinstance(x, argparse._SubParsersAction))
    return subs.choices[cmd]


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


def parse(parser: argparse.ArgumentParser, argv: list[str]):
    """Flags, with a run file's values (``--config``) as the defaults they override."""
    a = parser.parse_args(argv)
    if a.cmd == "run":
        from bench import runfile

        run = _subparser(parser, "run")
        flag_defaults = runfile.defaults(run)
        if a.config:
            run.set_defaults(**runfile.load(a.config, run))
            a = parser.parse_args(argv)
        a.run_file = runfile.resolved(a, flag_defaults)
        missing = [f"--{k}" for k in ("policy", "suite") if not getattr(a, k)]
        if missing:  # required, from the command line or the run file
            run.error(f"the following arguments are required: {', '.join(missing)}")
    return a


def main(argv=None) -> int:
    parser = build_parser()
    argv = _negative_values(list(sys.argv[1:] if argv is None else argv))
    try:
        a = parse(parser, argv)
        _refuse_empty(parser, a)
        if a.cmd == "run" and a.print_config:
            from bench import runfile

            print(runfile.dump(a.run_file), end="")
            return 0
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
