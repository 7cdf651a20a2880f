"""A run: plan it, write or check its manifest, resume what is left, hand it to an executor.

Non-obvious behaviours:
- The plan is checked against the run dir's rows before anything is written: rows of another
  plan under the same options (an input file changed, another harness version) are refused.
- A resume runs only the keys with no row (and, with ``--retry-errors``, those whose row is an
  error); with nothing left it still sweeps unfinished videos and says "run dir: PATH".
- A start that fails before any episode leaves nothing: the run dir it created is removed.
- The executor is the local one (spawned processes; ``bench.execution.local``) or Ray's
  (``bench.execution.ray_executor``); both write through this run's one RunDir.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from bench.core.errors import BenchError, Interrupted
from bench.core.provenance import versions
from bench.execution.base import ExecOptions, Summary
from bench.execution.local import LocalExecutor
from bench.execution.ray_executor import RayExecutor
from bench.execution.rundir import RunDir
from bench.suites import plan

if TYPE_CHECKING:
    from bench.core.spec import EpisodeSpec
    from bench.suites.config import RunConfig

__all__ = ["ExecOptions", "Summary", "input_fingerprint", "run"]


def input_fingerprint(cfg: RunConfig) -> dict:
    """The content of input files the config names by path only, so a resume (or another
    shard's machine) cannot change it silently: --classification sets the difficulty levels
    rows carry (not their keys); --liberoplus-assets DIR holds the scenes, textures and meshes
    the light, background and add variants are built from (call after plan(cfg), which reads
    them)."""
    out = {}
    extra = cfg.as_dict().get("extra") or {}  # the suite options, as the manifest holds them
    path = extra.get("classification")
    if path:
        try:
            out["classification_sha256"] = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        except OSError as e:
            raise BenchError(f"--classification {path} cannot be read ({e.strerror})") from None
    if extra.get("liberoplus_assets"):
        from bench.sim.liberoplus_assets import assets_fingerprint

        sha = assets_fingerprint(extra["liberoplus_assets"])
        if sha:
            out["liberoplus_assets_sha256"] = sha
    return out


def run(cfg: RunConfig, opts: ExecOptions, executor=None) -> Summary:
    """``executor``: in place of the one ``opts.executor`` names, a callable taking an
    Executor's arguments whose ``policy_class`` the manifest names (a live policy:
    ``bench.execution.inprocess.Live``)."""
    specs = _plan(cfg)
    rd = RunDir(opts.out, shard=f"shard{opts.shard[0]}of{opts.shard[1]}" if opts.shard else "")
    done = rd.open(cfg.as_dict(), _manifest(cfg, opts, specs, executor),
                   check=_same_plan([s.episode_key for s in specs], opts.out))
    try:
        mine = specs[opts.shard[0]::opts.shard[1]] if opts.shard else specs
        todo = [s for s in mine if s.episode_key not in done
                or (opts.retry_errors and done[s.episode_key]["status"] != "ok")]
        summary = Summary(planned=len(mine), skipped=len(mine) - len(todo))
        if not todo:
            from bench.sim.video import sweep_partials

            sweep_partials(rd.path / "videos", mine)  # what a start killed outright left
            _sweep_side_outputs(rd.path, mine)
            rd.announce()
            return summary
        t0 = time.time()
        _execute(cfg, opts, rd, summary, todo, mine, executor)
        summary.wall_s = time.time() - t0
        return summary
    except BaseException as e:
        _failed_start(rd, opts, e)
        raise
    finally:
        rd.close()


def _plan(cfg: RunConfig) -> list[EpisodeSpec]:
    specs = plan(cfg)
    if not specs:  # a run dir of nothing, exit 0, would read as a finished run
        raise BenchError("these options select no episodes (the filters leave none: "
                         "--tasks, --dimensions, --difficulty, --classification, ...); widen "
                         "them (bench list --suite ... shows what a filter keeps)")
    keys = [s.episode_key for s in specs]
    if len(set(keys)) != len(keys):
        raise BenchError("internal: the plan has duplicate episode keys")
    return specs


def _manifest(cfg: RunConfig, opts: ExecOptions, specs: list[EpisodeSpec],
              executor=None) -> dict:
    """What the manifest records beside the config: the command, versions, protocol, policy
    and the environment fingerprint (compared on resume)."""
    from bench.core.provenance import fingerprint
    from bench.sim.render import setup_gl
    from policies import policy_class

    pcls = getattr(executor, "policy_class", None) or policy_class(cfg.policy)
    manifest = {"command": list(opts.command), "versions": versions(),
                "protocol": {"name": cfg.protocol, **_protocol_table(cfg, specs)},
                "seeds": list(cfg.seeds), "n_planned": len(specs),
                "policy": {"name": cfg.policy, "class": f"{pcls.__module__}.{pcls.__name__}",
                           "declared_protocol": pcls.protocol, "config": cfg.policy_config},
                "renderer": os.environ.get("MUJOCO_GL") or "auto"}
    if opts.run_file is not None:
        manifest["run_file"] = opts.run_file
    setup_gl()  # the renderer is part of the environment fingerprint
    manifest["renderer"] = os.environ.get("MUJOCO_GL")
    # The workers render, not this process: the first worker's GL implementation is recorded
    # (RunDir.check_fingerprint_key) and every later one must match it. Reading it here would
    # cost every `bench run` a robosuite import and a GL context (~1.5 s).
    manifest["fingerprint"] = {**fingerprint(), **input_fingerprint(cfg)}
    return manifest


def _same_plan(keys: list[str], out: str):
    """The check a run dir's rows must pass: the same options plan other episodes now (an
    input file changed, another harness version), and the two plans' rows must never mix."""
    def check(done: dict) -> None:
        stray = set(done) - set(keys)
        if stray:
            raise BenchError(
                f"{len(stray)} of the {len(done)} episodes in {out} are not in this plan, "
                "though the options are the same (an input file changed, such as the "
                "--classification JSON, or another version of the harness wrote them); pass a "
                "new --out" if stray != set(done) else
                f"none of the {len(done)} episodes in {out} belong to this plan (written by "
                "another version of the harness?); pass a new --out")
    return check


def _execute(cfg: RunConfig, opts: ExecOptions, rd: RunDir, summary: Summary,
             todo: list[EpisodeSpec], mine: list[EpisodeSpec], executor=None) -> None:
    from bench.sim.video import sweep_partials

    executor = executor or (RayExecutor if opts.executor == "ray" else LocalExecutor)
    try:
        executor(cfg, opts, rd, summary, os.environ.get("MUJOCO_GL", "")).run(todo)
    finally:
        # the workers are gone: what they left unfinished is no video (also of an earlier
        # start killed outright, or one with --video where this one has none)
        sweep_partials(rd.path / "videos", mine)
        _sweep_side_outputs(rd.path, mine)


def _sweep_side_outputs(path: Path, mine: list[EpisodeSpec]) -> None:
    """Traces and recordings left unfinished, as videos are (bench.sim.traces)."""
    from bench.sim.traces import sweep_partials

    sweep_partials(path, mine)


def _failed_start(rd: RunDir, opts: ExecOptions, e: BaseException) -> None:
    """A start that failed before any episode leaves nothing; Ctrl-C says what was saved."""
    removed = rd.discard_if_unused()
    if removed and rd.announced:  # else the error line alone: the dir is as it was, absent
        print(f"{opts.out}: removed (no episode was written)", file=sys.stderr)
    if isinstance(e, KeyboardInterrupt) and not rd.rows_written:
        # not "finished episodes are saved": this start saved none
        raise Interrupted("interrupted before any episode finished; nothing was saved"
                          if removed else "interrupted before this start finished an "
                          "episode (no episode row was written); run the same command to "
                          "resume") from None


def _protocol_table(cfg: RunConfig, specs: list[EpisodeSpec]) -> dict:
    by_suite = {}
    for s in specs:
        by_suite.setdefault(s.task_suite, {"max_steps": s.max_steps, "wait_steps": s.wait_steps,
                                           "replan_steps": s.replan_steps})
    return {"per_suite": by_suite}
