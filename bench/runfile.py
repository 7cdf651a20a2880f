"""Run files: ``bench run --config sweep.toml``. A file's keys are ``bench run``'s flags, with
``-`` or ``_`` (``episodes_per_task = 2``), each value of the flag's type; a flag given on the
command line wins over the file. ``--print-config`` writes the resolved file, and every run dir's
manifest keeps it as ``run_file``, so ``bench run --config RUN_DIR/manifest.json`` runs the same
sweep again.

    policy = "scripted"
    suite = "libero_spatial"
    tasks = [0, 1]            # or "0-1"
    episodes_per_task = 2
    perturb = ["camera:level=3"]
"""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path

from bench.core.errors import BenchError

#: flags that say how to read or print the file, not what to run
NOT_IN_FILE = ("config", "print_config", "help")


def _actions(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {a.dest: a for a in parser._actions if a.dest not in NOT_IN_FILE and a.option_strings}


def read(path: str) -> dict:
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as e:
        raise BenchError(f"--config {path}: cannot be read ({e.strerror})") from None
    if p.suffix == ".json":  # a run dir's manifest
        try:
            data = json.loads(text).get("run_file")
        except (ValueError, AttributeError):
            data = None
        if not isinstance(data, dict):
            raise BenchError(f"--config {path}: not a run file and no manifest with a run_file "
                             "(a harness that predates run files wrote none); give a .toml run file")
        return data
    try:
        return tomllib.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise BenchError(f"--config {path}: not valid TOML ({e}); fix the file") from None


def _value(path: str, key: str, act: argparse.Action, v):
    """A file value as the flag would have parsed it, or a one-line error naming the key."""
    def bad(want: str):
        return BenchError(f"--config {path}: {key} must be {want}, got {v!r}")

    if isinstance(act, argparse._StoreTrueAction):
        if not isinstance(v, bool):
            raise bad("true or false")
        return v
    if isinstance(act, argparse._AppendAction):
        items = v if isinstance(v, list) else [v]
        if not all(isinstance(x, str) for x in items):
            raise bad("a string or a list of strings")
        return list(items)
    if act.type is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise bad("a whole number")
        out = v
    elif act.type is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise bad("a number")
        out = float(v)
    elif isinstance(v, list) and all(isinstance(x, (str, int)) and not isinstance(x, bool)
                                     for x in v):
        out = ",".join(str(x) for x in v)  # tasks = [0, 3] is --tasks 0,3
    elif isinstance(v, (str, int, float)) and not isinstance(v, bool):
        out = str(v)
    else:
        raise bad("a string")
    if act.choices is not None and out not in act.choices:
        raise BenchError(f"--config {path}: {key} must be one of "
                         f"{', '.join(map(str, act.choices))}, got {v!r}")
    return out


def load(path: str, parser: argparse.ArgumentParser) -> dict:
    """The file's values by flag dest, each checked against the flag's type and choices."""
    data = read(path)
    acts = _actions(parser)
    out = {}
    for key, v in data.items():
        dest = key.replace("-", "_")
        if dest not in acts:
            raise BenchError(f"--config {path}: unknown key {key!r}; bench run takes "
                             + ", ".join(sorted(acts)))
        if dest in out:
            raise BenchError(f"--config {path}: {key} is given twice; give it once")
        out[dest] = _value(path, key, acts[dest], v)
    return out


def defaults(parser: argparse.ArgumentParser) -> dict:
    """The flags' own defaults (take them before a file's values replace them)."""
    return {dest: act.default for dest, act in _actions(parser).items()}


def resolved(a: argparse.Namespace, flag_defaults: dict) -> dict:
    """The run's flags that differ from their own defaults (the file and the command line
    merged)."""
    out = {}
    for dest, default in flag_defaults.items():
        v = getattr(a, dest, None)
        if v is None or v == default or v == []:
            continue
        out[dest] = v
    return out


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return json.dumps(str(v), ensure_ascii=False)


def dump(values: dict) -> str:
    lines = ["# bench run --config FILE: the flags of this run (a flag given with it wins)"]
    lines += [f"{k} = {_toml(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"
