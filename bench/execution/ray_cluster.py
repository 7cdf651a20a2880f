"""The Ray driver's side of a cluster: connecting to it, and reading why an actor could not
start. Nothing here imports Ray at module level (``connect`` does, when called)."""

from __future__ import annotations

import os

from bench.core.errors import BenchError


def connect(opts):
    """Ray, connected to ``--ray-address`` or to a local instance it starts."""
    try:
        import ray
    except ImportError:
        raise BenchError("--executor ray needs Ray: pip install 'ray[default]'") from None
    if ray.is_initialized():
        return ray
    if opts.ray_address:
        check_reachable(opts.ray_address)
        try:
            ray.init(address=opts.ray_address, log_to_driver=False)
        except Exception as e:  # AuthenticationError, ConnectionError, version mismatch
            raise BenchError(f"--ray-address {opts.ray_address}: Ray could not "
                             f"connect: {first_line(e)}") from None
    else:
        ray.init(num_cpus=max(1, opts.workers) + int(opts.ray_policy_actors or 0),
                 include_dashboard=False, log_to_driver=False)
    return ray


def first_line(e: BaseException) -> str:
    """An exception's first non-empty line (Ray's messages span several)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return lines[0] if lines else type(e).__name__


#: how long an env actor may take to be placed and load its policy before the run gives up
#: (BENCH_RAY_START_TIMEOUT_S overrides it)
_t = os.environ.get("BENCH_RAY_START_TIMEOUT_S", "600")
START_TIMEOUT_S = int(_t) if _t.isdigit() and int(_t) > 0 else 600


def check_reachable(address: str, timeout: float = 10.0) -> None:
    """Fail in seconds, not minutes of Ray's retries, when HOST:PORT does not answer."""
    import socket

    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto" and other forms: Ray resolves them
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as e:
        raise BenchError(f"--ray-address {address}: nothing answers there ({e.strerror or e}); "
                         "start the head with `ray start --head --port=PORT` or fix the "
                         "address") from None


def startup_error(text: str) -> str:
    """The one line that says why a Ray env actor could not start (Ray wraps the traceback)."""
    import re

    for line in reversed(text.splitlines()):
        # the error's class as a traceback names it: bench.core.errors.BenchError, ...
        m = re.match(r"\s*(?:[\w.]+\.)?(?:BenchError|DependencyNotInstalled|SpecMismatch)"
                     r": (.+)", line)
        if m:
            return m.group(1)
    last = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return f"a Ray worker could not start: {last[-1] if last else 'no reason given'}"
