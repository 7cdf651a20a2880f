"""``bench view RUN_DIR``: open a run dir's rerun recordings (``bench run ... --record rerun``).

It picks the recordings (``recordings/<episode_key>.rrd``) of the episodes asked for (all of
them, those of ``--task``, or one ``--episode`` key or key prefix) and opens them in rerun's
viewer, the native one, or, with ``--web`` or where there is no display (neither ``DISPLAY``
nor ``WAYLAND_DISPLAY`` set), its web viewer: rerun serves the files and the viewer over HTTP
on this machine's loopback interface and ``bench view`` prints the address to open. It runs
until the viewer is closed or Ctrl-C. A recording stands for an episode only beside its row,
so one without a row (a run killed between the two) is left out.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import urllib.parse
from pathlib import Path

from bench.core.errors import BenchError

RECORDINGS = "recordings"  # bench.sim.recording.RECORDINGS, without importing rerun


def register_cli(subparsers, commands: dict) -> None:
    """Add ``bench view`` to the CLI's subparsers and its handler to ``commands``."""
    p = subparsers.add_parser("view", help="open a run dir's rerun recordings (--record rerun)")
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--task", help="only this task's episodes: a task id (3), or SUITE:ID "
                   "(libero_goal:3) where the run dir holds several suites")
    p.add_argument("--episode", metavar="KEY", help="only this episode: its episode_key, or "
                   "a prefix of it that names one episode")
    p.add_argument("--web", action="store_true", help="serve rerun's web viewer on "
                   "127.0.0.1 instead of opening the native viewer (the default where no "
                   "display is set)")
    p.add_argument("--port", type=int, default=9090, help="the web viewer's HTTP port "
                   "(default 9090; 0 picks a free one)")
    p.add_argument("--list", action="store_true", help="print the recordings it would open, "
                   "one per line, and exit")
    commands["view"] = cmd_view


def select(run_dir, task: str | None = None, episode: str | None = None) -> list[Path]:
    """The recordings to open, in the rows' order (a one-line BenchError for none)."""
    from bench.execution.rundir import MANIFEST, latest_by_key, read_rows

    run = Path(run_dir)
    if not run.is_dir():
        raise BenchError(f"{run} is not a directory; give a run dir written by `bench run`")
    if not (run / MANIFEST).is_file():
        raise BenchError(f"{run} is not a run dir (no {MANIFEST}); give a run dir written by "
                         "`bench run`")
    rows = []
    for p in sorted(run.glob("episodes*.csv")):
        rows.extend(read_rows(p))
    latest = latest_by_key(rows)
    folder = run / RECORDINGS
    try:
        have = {p.stem for p in folder.iterdir() if p.suffix == ".rrd" and p.is_file()}
    except OSError:
        have = set()
    have &= set(latest)
    if not have:
        raise BenchError(f"{run} holds no recordings ({folder} has no .rrd of an episode); "
                         "record them with bench run ... --record rerun")
    keys = [k for k in latest if k in have]
    if episode is not None:
        hits = [k for k in latest if k.startswith(episode.strip().lower())] if episode.strip() \
            else []
        if not hits:
            raise BenchError(f"--episode {episode}: no episode of {run} has that key (see "
                             "the episode_key column of its episodes.csv)")
        if len(hits) > 1:
            raise BenchError(f"--episode {episode} names {len(hits)} episodes of {run} "
                             f"({', '.join(hits[:3])}{', ...' if len(hits) > 3 else ''}); give "
                             "more of the key")
        if hits[0] not in have:
            raise BenchError(f"episode {hits[0]} of {run} has no recording (it was run "
                             "without --record rerun, or it errored)")
        keys = hits
    if task is not None:
        suite, _, tid = task.rpartition(":")
        if not tid.strip().isdigit():
            raise BenchError(f"--task must be a task id (3) or SUITE:ID (libero_goal:3), got "
                             f"{task!r}")
        keys = [k for k in keys if latest[k]["task_id"] == str(int(tid))
                and (not suite or latest[k]["task_suite"] == suite)]
        if not keys:
            raise BenchError(f"--task {task}: no recording of that task in {run}"
                             + (" for that episode" if episode else ""))
    return [folder / f"{k}.rrd" for k in keys]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rerun_binary() -> str:
    """rerun-sdk's viewer binary (``rerun_cli/rerun``), run directly: its ``rerun`` script and
    ``python -m rerun`` start it as a child of their own, which outlives them when they are
    stopped."""
    import importlib.util
    import shutil

    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        exe = Path(spec.origin).parent / "rerun"
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(exe)
    exe = shutil.which("rerun")
    if exe is None:
        raise BenchError("rerun's viewer is not installed (no rerun_cli in this environment, "
                         "no rerun on PATH): pip install rerun-sdk")
    return exe


def viewer_command(files: list[Path], web: bool, port: int = 9090) -> tuple[list[str], str]:
    """The rerun command that opens ``files``, and the address to print (web only)."""
    cmd = [rerun_binary()]
    if not web:
        return cmd + [str(f) for f in files], ""
    http = port or free_port()
    grpc = free_port()
    url = (f"http://127.0.0.1:{http}/?url="
           + urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/relay", safe=""))
    return cmd + ["--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(http),
                  "--port", str(grpc), *map(str, files)], url


def _die_with_parent() -> None:
    """In the viewer's process: the kernel ends it when ``bench view`` ends (Linux)."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def cmd_view(a) -> int:
    files = select(a.run_dir, a.task, a.episode)
    if a.list:
        print("\n".join(map(str, files)))
        return 0
    if not 0 <= a.port <= 65535:
        raise BenchError(f"--port must be in 0..65535, got {a.port}")
    display = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    web = a.web or not display
    cmd, url = viewer_command(files, web, a.port)
    what = f"{len(files)} recording{'s' if len(files) != 1 else ''} of {a.run_dir}"
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent,
                                env={**os.environ, "RERUN_ANALYTICS": "0"})
    except OSError as e:
        raise BenchError(f"cannot start rerun's viewer ({e.strerror}); is rerun-sdk "
                         "installed in this environment?") from None
    if web:
        note = "" if a.web else " (no DISPLAY: the web viewer)"
        print(f"bench view: {what} at {url}{note}; Ctrl-C stops it", file=sys.stderr,
              flush=True)
    else:
        print(f"bench view: {what} in rerun's viewer", file=sys.stderr, flush=True)

    def stop(*_):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, stop)
    try:
        rc = proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        return 0
    finally:
        signal.signal(signal.SIGTERM, old)
    if rc != 0:
        raise BenchError(f"rerun's viewer exited with status {rc} (its messages are above)")
    return 0
