"""Parsing of the harness's small option languages: values, key=value lists, integer lists and
ranges, a policy's keyword arguments; and an argparse parser whose errors are one line."""

from __future__ import annotations

import argparse
import collections

from bench.core.errors import BenchError

def parse_value(v: str):
    low = v.lower()
    if low in ("true", "false"):
        return low == "true"
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return v


class Malformed(BenchError):
    """Not key=value[,key=value...] (a caller may say what the keys are)."""


def parse_kv(text: str, what: str) -> dict:
    out = {}
    for part in filter(None, text.split(",")):
        k, sep, v = part.partition("=")
        if not sep or not k.strip():
            raise Malformed(f"Malformed {what} {text!r}: expected key=value[,key=value...]")
        if k.strip() in out:
            raise BenchError(f"{what} {text!r} gives {k.strip()} twice; give it once")
        out[k.strip()] = parse_value(v.strip())
    return out


#: the most integers one list option may name (a sweep's tasks, seeds or levels are far fewer)
MAX_LIST = 100_000


def int_list(text: str, what: str) -> tuple[int, ...]:
    try:
        out = []
        for part in text.split(","):
            if "-" in part.strip()[1:]:
                a, b = (int(x) for x in part.split("-", 1))
                if a > b:
                    raise BenchError(f"{what}: the range {part.strip()!r} is empty; write it low-high")
                if b - a + 1 + len(out) > MAX_LIST:
                    raise BenchError(f"{what} names more than {MAX_LIST:,} values ({part.strip()!r});"
                                     " give the ones you mean")
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise BenchError(f"{what} must be comma-separated integers (or ranges a-b), got {text!r}") from None
    dup = sorted(x for x, n in collections.Counter(out).items() if n > 1)
    if dup:
        raise BenchError(f"{what} lists {', '.join(map(str, dup))} more than once: {text!r}")
    return tuple(out)


def policy_config(pcls, name: str, policy_args: list[str], flags: dict) -> dict:
    """The policy's keyword arguments from --policy-arg K=V (each key once) and the flags that
    name one (--checkpoint, ...); a key its constructor does not take is refused here, before a
    run dir is opened or a worker started, with the keys it does take."""
    import inspect

    conf, where = {}, {}
    for kv in policy_args:
        for k, v in parse_kv(kv, "--policy-arg").items():
            if k in conf:
                raise BenchError(f"--policy-arg {k} is given twice ({where[k]} and {kv!r}); "
                                 "give it once")
            conf[k], where[k] = v, repr(kv)
    for flag, v in flags.items():
        if v is None or v == "":
            continue
        if flag in conf:
            raise BenchError(f"--{flag} and --policy-arg {flag}= both set {flag}; give one")
        conf[flag], where[flag] = v, f"--{flag}"
    keys = getattr(pcls, "config_keys", lambda: None)()
    if keys is not None:
        takes = sorted(keys)
    else:
        try:
            params = inspect.signature(pcls).parameters
        except (TypeError, ValueError):  # no signature to read: the constructor has the last word
            return conf
        if any(p.kind is p.VAR_KEYWORD for p in params.values()):
            return conf
        takes = [k for k, p in params.items()
                 if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    bad = [k for k in conf if k not in takes]
    if bad:
        what = where[bad[0]] if where[bad[0]].startswith("--") else f"--policy-arg {bad[0]}"
        raise BenchError(f"{what}: policy {name!r} takes no {bad[0]!r}; it takes "
                         + (", ".join(takes) if takes else "no arguments"))
    try:  # values, as far as the class can tell without loading anything
        getattr(pcls, "check_config", lambda c: None)(conf)
    except (TypeError, ValueError) as e:
        raise BenchError(f"Bad config for policy {name!r}: {e}") from None
    return conf


class Parser(argparse.ArgumentParser):
    """argparse's errors in one line (what was wrong, where to look), not a usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

