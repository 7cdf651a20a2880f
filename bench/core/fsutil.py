"""Whole-file writes: a temp file beside the target, then a rename over it."""

from __future__ import annotations

import os
from pathlib import Path

def atomic_write(path: Path, text: str, durable: bool = False) -> None:
    """Write a whole file or nothing: a temp file beside it, then a rename over it. With
    ``durable`` (a run dir's manifest) the temp file and the dir are fsynced too, so a reboot
    right after cannot leave an empty manifest beside rows; a cache file, which is rebuilt when
    it is missing, is spared the fsyncs (thousands per LIBERO-Plus plan)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    if durable:
        durable_write(tmp, text)
    else:
        tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
    if durable:
        fsync_dir(path.parent)


def durable_write(path: Path, text: str) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)

