"""The package's imports flow one way: no circle, and no module imports a higher layer.

Every ``import`` counts, function-level ones included (they hide circles from Python but
not from a reader). Run ``python tests/test_import_graph.py`` to print the graph's layers
and any offending edge.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import dgfusion

PACKAGE = Path(dgfusion.__file__).resolve().parent  # the installed package, wherever it is

# Lowest first. A module belongs to the longest prefix listed; it may import its own layer and lower ones.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("dgfusion._core", "dgfusion.conventions", "dgfusion.checks", "dgfusion.fileio", "dgfusion.structures"),
    ("dgfusion.ops",),
    ("dgfusion.config.schema",),
    ("dgfusion.data",),
    ("dgfusion.models",),
    ("dgfusion.engine.config",),  # the engine's stage config: the detector config holds it
    ("dgfusion.config", "dgfusion.configs"),
    ("dgfusion.evaluation",),
    ("dgfusion.engine",),
    ("dgfusion.tools",),
    ("dgfusion.commands",),
    ("dgfusion.cli", "dgfusion.__main__", "dgfusion"),
)


def modules() -> dict[str, Path]:
    """``{dotted name: file}`` of every module of the package (a package is its ``__init__``)."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    out["dgfusion._core"] = PACKAGE / "_core.pyi"
    return out


def imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The package modules ``name`` imports (``from a import b`` is ``a.b`` when that is a module)."""
    if path.suffix != ".py":
        return set()
    is_package = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(name, is_package, node.module, node.level)
            for alias in node.names:
                found.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base)
    return {_owner(m, known) for m in found if m == "dgfusion" or m.startswith("dgfusion.")} - {name, None}


def _absolute(name: str, is_package: bool, module: str | None, level: int) -> str:
    if level == 0:
        return module or ""
    parts = name.split(".") if is_package else name.split(".")[:-1]
    parts = parts[: len(parts) - (level - 1)]
    return ".".join(parts + ([module] if module else []))


def _owner(module: str, known: set[str]) -> str | None:
    """The longest known module that ``module`` names (an attribute path resolves to its module)."""
    while module and module not in known:
        module = module.rpartition(".")[0]
    return module or None


def layer(module: str) -> int:
    best, rank = -1, None
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, rank = len(p), i
    if rank is None:
        raise AssertionError(f"{module} is in no layer of LAYERS")
    return rank


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imports(name, path, known) for name, path in mods.items()}


def upward_edges(g: dict[str, set[str]]) -> list[str]:
    return sorted(f"{a} (layer {layer(a)}) -> {b} (layer {layer(b)})"
                  for a, targets in g.items() for b in targets if layer(b) > layer(a))


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(g.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(g):
        if v not in index:
            visit(v)
    return found


def test_every_module_has_a_layer():
    for name in modules():
        layer(name)


def test_no_import_circle():
    assert cycles(graph()) == []


def test_no_import_points_to_a_higher_layer():
    assert upward_edges(graph()) == []


def test_the_walker_sees_a_function_level_circle(tmp_path):
    # the walker itself: a circle made only by a function-level import is found
    g = {"dgfusion.data.a": {"dgfusion.data.b"}, "dgfusion.data.b": {"dgfusion.data.a"}, "dgfusion.ops": set()}
    assert cycles(g) == [["dgfusion.data.a", "dgfusion.data.b"]]
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from dgfusion.engine import train\n")
    known = {"dgfusion.engine", "dgfusion.engine.train", "dgfusion.data.m"}
    assert imports("dgfusion.data.m", src, known) == {"dgfusion.engine.train"}
    assert upward_edges({"dgfusion.data.m": {"dgfusion.engine.train"}, "dgfusion.engine.train": set()}) == [
        "dgfusion.data.m (layer 3) -> dgfusion.engine.train (layer 8)"]


if __name__ == "__main__":
    g = graph()
    for i, prefixes in enumerate(LAYERS):
        print(f"layer {i}: {', '.join(prefixes)}")
    print("\ncircles:", *(" <-> ".join(c) for c in cycles(g)) or ["none"], sep="\n  ")
    print("\nupward edges:", *upward_edges(g) or ["none"], sep="\n  ")
