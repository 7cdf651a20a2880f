"""The import graph of bench/, policies/ and perturbations/ has layers and no cycles.

Every import counts, a function-local one too (a cycle dodged inside a function is still a
cycle); only imports under ``if TYPE_CHECKING:`` are left out, since they never run.
"""

from __future__ import annotations

import ast
from pathlib import Path

from tests.helpers import ROOT

PACKAGES = ("bench", "policies", "perturbations")

#: bottom to top: a module may import from its own layer and the layers below it, never above
LAYERS = (
    ("bench.core",),
    ("bench.sim",),
    ("policies", "perturbations"),
    ("bench.suites",),
    ("bench.execution", "bench.envs"),
    ("bench.reporting",),
    ("bench.api",),
    ("bench.cli", "bench.runfile", "bench.preview", "bench"),
)
#: packages in one layer that must not import each other
INDEPENDENT = (("policies", "perturbations"),)


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _type_checking_only(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def imports_of(path: Path, modules: set[str], root: Path = ROOT) -> set[str]:
    """The project modules a file imports (``from a import b`` is ``a.b`` when that is a module)."""
    me = module_name(path, root)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out: set[str] = set()

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if _type_checking_only(child):
                for sub in child.orelse:
                    visit(sub)
                continue
            if isinstance(child, ast.Import):
                out.update(a.name for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    anchor = package.split(".")[: len(package.split(".")) - child.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                for a in child.names:
                    full = f"{base}.{a.name}"
                    out.add(full if full in modules else base)
            visit(child)

    visit(ast.parse(path.read_text(encoding="utf-8")))
    return {m for m in out if m.split(".")[0] in PACKAGES and m != me}


def graph(root: Path = ROOT) -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in (root / pkg).rglob("*.py")]
    modules = {module_name(p, root) for p in files}
    g = {}
    for p in files:
        deps = set()
        for m in imports_of(p, modules, root):
            while m not in modules and "." in m:  # an attribute of a module
                m = m.rpartition(".")[0]
            if m in modules:
                deps.add(m)
        g[module_name(p, root)] = deps
    return g


def layer_of(module: str) -> tuple[int, str]:
    best = None
    for i, names in enumerate(LAYERS):
        for n in names:
            if (module == n or module.startswith(n + ".")) and (best is None or len(n) > len(best[1])):
                best = (i, n)
    assert best is not None, f"{module} is in no layer: add it to LAYERS"
    return best


def test_every_import_goes_down_the_layers():
    bad = []
    for mod, deps in sorted(graph().items()):
        here, unit = layer_of(mod)
        for d in sorted(deps):
            there, other = layer_of(d)
            if there > here:
                bad.append(f"{mod} (layer {LAYERS[here]}) imports {d} (layer {LAYERS[there]})")
            elif there == here and unit != other and any(
                    {unit, other} <= set(pair) for pair in INDEPENDENT):
                bad.append(f"{mod} imports {d}: {unit} and {other} are independent")
    assert not bad, "upward imports:\n" + "\n".join(bad)


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def strong(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            strong(v)
    return out


def test_there_are_no_import_cycles():
    g = graph()
    # a package's __init__ that imports its own submodules is not a cycle of the design
    found = [c for c in cycles(g) if not all(m == c[0] or m.startswith(c[0] + ".") for m in c)]
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_the_check_sees_function_local_imports_and_skips_type_checking_ones(tmp_path):
    src = ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import bench.cli\n"
           "def f():\n    from bench.execution import runner\n")
    for name in ("bench/__init__.py", "bench/cli.py", "bench/execution/__init__.py",
                 "bench/execution/runner.py", "bench/core/__init__.py"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("")
    (tmp_path / "bench" / "core" / "probe.py").write_text(src)
    assert graph(tmp_path)["bench.core.probe"] == {"bench.execution.runner"}
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_file_refers_to_notes_outside_the_repo():
    """A user's clone has only the repo: no file may point at a sibling folder of notes."""
    import subprocess

    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    needles = ("../" + "shared", "PROTOCOL" + ".md", 'parent / "' + 'shared"')
    bad = [f"{f}: {n}" for f in files if (ROOT / f).is_file() and f != "CHANGELOG.md"
           for n in needles if n in (ROOT / f).read_text(errors="replace")]
    assert not bad, bad


def test_opening_a_file_beside_the_repo_fails_the_test():
    from tests.guard import OUTSIDE

    start = len(OUTSIDE.seen)
    beside = OUTSIDE.beside[0] if OUTSIDE.beside else None
    outside = Path(beside or "/a-folder-no-checkout-has") / "no-such-notes.md"
    strict, OUTSIDE.strict = OUTSIDE.strict, True
    try:
        open(outside)
    except OSError:
        pass
    finally:
        OUTSIDE.strict = strict
    assert OUTSIDE.seen[start:] == [str(outside)]
    del OUTSIDE.seen[start:]  # this one was on purpose
    # every folder beside the checkout is out of bounds, also where /tmp holds the checkout
    assert not any(OUTSIDE.ok(b + "/notes.md") for b in OUTSIDE.beside)
    assert OUTSIDE.ok(str(ROOT / "docs" / "protocol.md"))
