"""The package's import graph: every ``import`` of an ``mcengine`` module (module level
and inside functions), its cycles, and imports that go up the layer order.

    python benchmarks/import_graph.py            # layers, cycles, upward imports
    python benchmarks/import_graph.py --dot      # the package graph in Graphviz dot

``tests/test_layers.py`` asserts that both lists are empty.
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "mcengine"

# Bottom to top. A module may import its own layer (without a cycle) and those below.
LAYERS: list[tuple[str, ...]] = [
    ("params", "metrics", "episode", "memo", "collector"),  # the core contract, and host-side helpers
    ("scenario", "plant", "qp"),  # the model's pieces
    ("control",),  # controller families, observers, the MPC
    ("config",),  # validation and plans
    ("rollout",),  # the tick, the CPU and batched rollouts
    ("results",),  # the store, provenance, output directories
    ("analysis",),  # reports, figures, sensitivity indices
    ("backends",),  # executors (Ray)
    ("studies",),  # the front-ends
    ("bench",),  # benchmarks
    ("cli", "__init__"),  # the command line and the lazy public API
]
TOP_LEVEL = {"params", "metrics", "episode", "memo", "collector", "cli", "__init__"}


def modules(root: Path = ROOT) -> dict[str, Path]:
    out = {}
    for p in sorted(root.rglob("*.py")):
        parts = list(p.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__" and len(parts) > 1:
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def edges(mods: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the mcengine modules it imports (anywhere in its body)."""

    def resolve(name: str) -> str:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name

    out: dict[str, set[str]] = defaultdict(set)
    for m, p in mods.items():
        is_pkg = p.name == "__init__.py"
        pkg = m if is_pkg else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(p.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    b = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    base = ".".join(b + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            for t in targets:
                if t.split(".")[0] == "mcengine":
                    r = resolve(t)
                    if r and r != m:
                        out[m].add(r)
    return out


def layer(module: str) -> int:
    parts = module.split(".")
    name = parts[1] if len(parts) > 1 else "__init__"
    for i, names in enumerate(LAYERS):
        if name in names:
            return i
    raise KeyError(f"{module}: in no layer of benchmarks/import_graph.py")


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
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

    sys.setrecursionlimit(10_000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def upward(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    return sorted((m, t) for m, ts in graph.items() for t in ts if layer(t) > layer(m))


def stray_top_level(mods: dict[str, Path]) -> list[str]:
    return sorted(m for m, p in mods.items() if p.parent == ROOT and p.stem not in TOP_LEVEL)


def main(argv: list[str]) -> int:
    mods = modules()
    graph = edges(mods)
    if "--dot" in argv:
        pkg = lambda m: ".".join(m.split(".")[:2])  # noqa: E731
        arrows = sorted({(pkg(m), pkg(t)) for m, ts in graph.items() for t in ts if pkg(m) != pkg(t)})
        print("digraph mcengine {\n  rankdir=BT;")
        print("\n".join(f'  "{a}" -> "{b}";' for a, b in arrows))
        print("}")
        return 0
    for i, names in enumerate(LAYERS):
        print(f"layer {i}: {', '.join(names)}")
    problems = {
        "cycles": cycles(graph),
        "upward imports": upward(graph),
        "stray top-level modules": stray_top_level(mods),
    }
    for what, items in problems.items():
        print(f"{what}: {len(items)}")
        for item in items:
            print("  ", " -> ".join(item) if isinstance(item, tuple) else item)
    return 1 if any(problems.values()) else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
