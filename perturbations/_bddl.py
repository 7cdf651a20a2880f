"""BDDL edits for perturbations that rebuild the scene: added (distractor) objects.

The edited file is written into a cache directory the harness owns
(``$XDG_CACHE_HOME/libero-bench/bddl/``), named by a hash of its content and written atomically,
so workers that need the same scene share one file and a half-written file is never read.
Only ``(:regions ...)``, ``(:objects ...)`` and ``(:init ...)`` gain entries; the language, the
fixtures, ``(:obj_of_interest ...)`` and the goal are untouched.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from pathlib import Path

from bench.core.errors import BenchError

#: fixture types that are the workspace surface objects are placed on
WORKSPACE_TYPES = ("table", "floor", "kitchen_table", "living_room_table", "study_table",
                   "coffee_table")
PARK_REGION = "bench_distractor_{i}_region"


def cache_dir() -> Path:
    from bench.sim.libero import cache_home

    return cache_home() / "bddl"


def _section(text: str, key: str) -> tuple[int, int]:
    """(start, end) of the ``(:key ...)`` block, end pointing at its closing parenthesis."""
    m = re.search(r"\(:" + key + r"\b", text)
    if not m:
        raise BenchError(f"BDDL has no (:{key} ...) block")
    depth = 0
    for i in range(m.start(), len(text)):
        if text[i] == "(":
            depth += 1
        elif text[i] == ")":
            depth -= 1
            if depth == 0:
                return m.start(), i
    raise BenchError(f"BDDL (:{key} ...) block is not closed")


def _names(block: str) -> list[tuple[str, str]]:
    """(instance, category) pairs of an ``(:objects ...)`` or ``(:fixtures ...)`` block."""
    out = []
    for line in block.splitlines():
        if " - " in line:
            names, cat = line.split(" - ", 1)
            out += [(n, cat.strip().strip(")").strip()) for n in names.replace("(:objects", "")
                    .replace("(:fixtures", "").split()]
    return out


def scene_objects(text: str) -> dict:
    """The objects, fixtures and workspace fixture of a BDDL problem."""
    s, e = _section(text, "objects")
    objects = _names(text[s:e])
    s, e = _section(text, "fixtures")
    fixtures = _names(text[s:e])
    ws = [n for n, c in fixtures if c in WORKSPACE_TYPES]
    if not ws:
        raise BenchError(f"BDDL has no workspace fixture ({', '.join(WORKSPACE_TYPES)})")
    return {"objects": objects, "fixtures": fixtures, "workspace": ws[0]}


def with_objects(text: str, added: list[tuple[str, str]], park: list[tuple[float, float]]) -> str:
    """The BDDL text with ``added`` (instance, category) objects, each ``On`` its own parking
    region of the workspace fixture (offsets ``park`` from the workspace centre, metres)."""
    info = scene_objects(text)
    taken = {n for n, _ in info["objects"] + info["fixtures"]}
    clash = [n for n, _ in added if n in taken]
    if clash:
        raise BenchError(f"BDDL already has object(s) named {clash}")
    # LIBERO's parser keeps one (:objects ...) line per category: a second line would replace it
    cats = [c for _, c in added]
    twice = sorted({c for c in cats if cats.count(c) > 1}
                   | {c for _, c in info["objects"]} & set(cats))
    if twice:
        raise BenchError(f"cannot add a second object of category {twice} to this BDDL")
    ws = info["workspace"]
    regions = "".join(
        f"\n      ({PARK_REGION.format(i=i)}\n          (:target {ws})\n          (:ranges (\n"
        f"              ({x - 1e-6:.6f} {y - 1e-6:.6f} {x + 1e-6:.6f} {y + 1e-6:.6f})\n"
        f"            )\n          )\n      )" for i, (x, y) in enumerate(park))
    objects = "".join(f"\n    {n} - {c}" for n, c in added)
    init = "".join(f"\n    (On {n} {ws}_{PARK_REGION.format(i=i)})"
                   for i, (n, _) in enumerate(added))
    # Edit from the end of the file backwards so earlier offsets stay valid.
    for key, extra in sorted((("regions", regions), ("objects", objects), ("init", init)),
                             key=lambda kv: -_section(text, kv[0])[1]):
        _, end = _section(text, key)
        head = text[:end].rstrip()
        text = head + extra + text[len(head):end] + text[end:]
    return text


def write_cached(text: str, stem: str) -> str:
    """Write ``text`` to the cache as ``<stem>.<hash>.bddl`` (atomically; reused if present)."""
    d = cache_dir()
    d.mkdir(parents=True, exist_ok=True)
    h = hashlib.sha256(text.encode()).hexdigest()[:16]
    path = d / f"{stem[:80]}.{h}.bddl"
    if path.is_file() and path.read_text(encoding="utf-8") == text:
        return str(path)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".bddl")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return str(path)
