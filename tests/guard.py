"""The suite reads nothing beside the repo (see OutsideReads)."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


class OutsideReads:
    """Every file a test process opens must lie in the repo, the interpreter and its packages,
    a temp or cache dir, or the system's own folders: a clone on a user's machine has nothing
    beside it (no sibling folder of notes or fixtures to read)."""

    def __init__(self):
        home = Path.home()
        allowed = {ROOT, Path(sys.prefix), Path(sys.base_prefix), Path(sys.exec_prefix),
                   Path(tempfile.gettempdir()), Path("/tmp"), Path("/var/tmp"), Path("/dev"),
                   Path("/proc"), Path("/sys"), Path("/etc"), Path("/usr"), Path("/lib"),
                   Path("/lib64"), Path("/run"), Path("/opt"), home / ".cache", home / ".config",
                   home / ".local", home / ".pyenv"}
        for var in ("XDG_CACHE_HOME", "LIBERO_CONFIG_PATH", "VIRTUAL_ENV", "TMPDIR"):
            if os.environ.get(var):
                allowed.add(Path(os.environ[var]))
        self.allowed = tuple(sorted(str(p.resolve()) for p in allowed))
        #: the folders beside the checkout (a clone under /tmp has them under an allowed root):
        #: all but temp dirs of test runs and hidden ones
        self.beside = tuple(sorted(
            str(d.resolve()) for d in ROOT.parent.iterdir()
            if d.is_dir() and d.resolve() != ROOT and not d.name.startswith((".", "pytest-of-"))
            and d.name not in ("ray", "tmp") and not any(
                a == str(d.resolve()) or a.startswith(str(d.resolve()) + "/")
                for a in self.allowed)))
        self.seen: list[str] = []
        #: BENCH_TEST_STRICT_READS=1 also fails a read anywhere else outside the allowed roots
        #: (a user's machine has system files of its own: off by default)
        self.strict = os.environ.get("BENCH_TEST_STRICT_READS") == "1"

    def ok(self, path: str) -> bool:
        if any(path == b or path.startswith(b + "/") for b in self.beside):
            return False  # a folder beside the checkout, even where that is under /tmp
        if self.strict:
            return any(path == a or path.startswith(a.rstrip("/") + "/") for a in self.allowed)
        return True

    def hook(self, event, args):
        if event != "open" or not args or not isinstance(args[0], (str, bytes, os.PathLike)):
            return
        path = os.fsdecode(args[0])
        full = os.path.realpath(path) if os.path.isabs(path) else os.path.realpath(
            os.path.join(os.getcwd(), path))
        if not self.ok(full):
            self.seen.append(full)


OUTSIDE = OutsideReads()
sys.addaudithook(OUTSIDE.hook)
