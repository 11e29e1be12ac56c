"""Imports only go down the layers, and no two files import each other (even lazily).

Layers, lowest first: ``jaxtog`` (the library) <- ``sim`` <- ``train`` <- ``eval``. A file
may import its own layer or a lower one. Every import statement counts, including those
inside functions (deferred imports hide a dependency, they do not remove it). A file
cycle (A imports B, B imports A, possibly through others) is an error even inside one
layer: it means neither file can be read or tested without the other.

``python tests/test_layering.py`` prints the graph's upward imports and cycles.
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("jaxtog", "sim", "train", "eval")          # lowest first


def package_files(root: Path = ROOT) -> dict[str, Path]:
    """``{dotted module name: file}`` of every module of the four packages."""
    out = {}
    for pkg in LAYERS:
        for path in sorted((root / pkg).rglob("*.py")):
            rel = path.relative_to(root).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of dotted ``name`` that is one of our modules."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        cand = ".".join(parts[:n])
        if cand in modules:
            return cand
    return None


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, int]]:
    """``[(imported module, line)]`` for every import statement in the file, at any depth."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                target = _resolve(a.name, modules)
                if target:
                    out.append((target, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                src = ".".join(base + ([node.module] if node.module else []))
            else:
                src = node.module or ""
            for a in node.names:          # "from pkg import mod" imports pkg.mod
                target = _resolve(f"{src}.{a.name}", modules) if a.name != "*" else None
                if target is None or target == _resolve(src, modules):
                    target = _resolve(src, modules)
                if target:
                    out.append((target, node.lineno))
    return [(t, ln) for t, ln in out if t != module]


def import_graph(root: Path = ROOT) -> tuple[dict[str, set[str]], dict[tuple[str, str], int]]:
    """``(edges {module: imported modules}, first line of each edge)``."""
    modules = package_files(root)
    edges: dict[str, set[str]] = {m: set() for m in modules}
    lines: dict[tuple[str, str], int] = {}
    for m, path in modules.items():
        for t, ln in imports_of(m, path, modules):
            edges[m].add(t)
            lines.setdefault((m, t), ln)
    return edges, lines


def _layer(module: str) -> int:
    return LAYERS.index(module.split(".")[0])


def upward_imports(edges: dict[str, set[str]], lines: dict[tuple[str, str], int]) -> list[str]:
    return sorted(f"{a}:{lines[a, b]} ({LAYERS[_layer(a)]}) imports {b} ({LAYERS[_layer(b)]})"
                  for a, targets in edges.items() for b in targets if _layer(b) > _layer(a))


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted.

    A package ``__init__`` importing its own submodules is not a cycle by itself: the
    submodules never import their ``__init__`` explicitly here."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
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
                found.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10000))
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(found)


# --------------------------------------------------------------------------- the checker
def test_the_walker_sees_deferred_and_relative_imports(tmp_path):
    for pkg in LAYERS:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "jaxtog" / "a.py").write_text("def f():\n    from train import b\n")
    (tmp_path / "train" / "b.py").write_text("from . import c\n")
    (tmp_path / "train" / "c.py").write_text("import train.b as bb\nfrom jaxtog.a import f\n")
    edges, lines = import_graph(tmp_path)
    assert edges["jaxtog.a"] == {"train.b"} and edges["train.b"] == {"train.c"}
    assert upward_imports(edges, lines) == ["jaxtog.a:2 (jaxtog) imports train.b (train)"]
    assert cycles(edges) == [["jaxtog.a", "train.b", "train.c"]]


# --------------------------------------------------------------------------- the repository
# Cycles left in files that other owners must change (each entry says how). Only these
# are tolerated, and only while they exist: once one is fixed, test_known_cycles_still_exist
# fails until its entry is removed, so the list can only shrink.
KNOWN_CYCLES: dict[tuple[str, ...], str] = {}


def test_no_upward_import():
    edges, lines = import_graph()
    bad = upward_imports(edges, lines)
    assert not bad, "imports that go up the layers jaxtog <- sim <- train <- eval:\n" + "\n".join(bad)


def test_no_import_cycle_between_files():
    edges, _ = import_graph()
    found = [c for c in cycles(edges) if tuple(c) not in KNOWN_CYCLES]
    assert not found, "file import cycles (deferred imports included):\n" + "\n".join(
        " <-> ".join(c) for c in found)


def test_known_cycles_still_exist():
    edges, _ = import_graph()
    gone = set(KNOWN_CYCLES) - {tuple(c) for c in cycles(edges)}
    assert not gone, f"fixed, remove from KNOWN_CYCLES: {sorted(gone)}"


if __name__ == "__main__":
    e, ln = import_graph()
    up, cyc = upward_imports(e, ln), cycles(e)
    print(f"{len(e)} modules, {sum(len(v) for v in e.values())} import edges")
    print(f"{len(up)} upward imports:", *up, sep="\n  ")
    print(f"{len(cyc)} cycles:", *(" <-> ".join(c) for c in cyc), sep="\n  ")
