"""Module seams: no import cycle inside `eprecon/` or `pipeline/`, and no module over
`MAX_MODULE_LINES` lines but the few in `OVERSIZED_ALLOWED`.

The import graph is read from the source with `ast` (nothing is imported): every
`import` / `from ... import` statement anywhere in a file counts, at module level or
inside a function, a class or a `try`: an import put inside a function still runs, so
a cycle behind it is still a cycle (it only fails later, at call time, or not at all
until the import order changes). `from package import name` is an edge to the module
`package.name` when there is one, else to the package's `__init__`; relative imports
are resolved against the importing module's package. Importing `a.b.c` runs the
`__init__` of `a` and `a.b` too, but those edges are left out: a package's `__init__`
re-exporting its modules while the modules import one another is not a cycle of
theirs.
"""

from __future__ import annotations

import ast
import fnmatch
import itertools
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("eprecon", "pipeline")
MAX_MODULE_LINES = 700

# Modules allowed over `MAX_MODULE_LINES`, as glob patterns relative to the repository
# root, each with why it is there. An entry goes once its module is under the limit.
OVERSIZED_ALLOWED: dict[str, str] = {
}


@dataclass(frozen=True)
class Edge:
    """`src` imports `dst` at `path`:`line` (`local`: inside a function or class)."""

    src: str
    dst: str
    path: str
    line: int
    local: bool


def module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every .py under `PACKAGES`."""
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _resolve(node: ast.Import | ast.ImportFrom, module: str, is_package: bool,
             known: set[str]) -> list[str]:
    """The project modules one import statement names."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name in known]
    if node.level:
        base = module.split(".") if is_package else module.split(".")[:-1]
        base = base[:len(base) - (node.level - 1)]
        target = ".".join([*base, node.module] if node.module else base)
    else:
        target = node.module or ""
    out = []
    for alias in node.names:
        sub = f"{target}.{alias.name}"
        if sub in known:
            out.append(sub)  # `from package import module`
        elif target in known:
            out.append(target)  # a name defined by the module or the package's __init__
    return list(dict.fromkeys(out))


def import_edges() -> list[Edge]:
    files = module_files()
    known = set(files)
    edges = []
    for module, path in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        local_lines = {n.lineno for scope in ast.walk(tree)
                       if isinstance(scope, (ast.FunctionDef, ast.AsyncFunctionDef,
                                             ast.ClassDef))
                       for n in ast.walk(scope) if isinstance(n, (ast.Import, ast.ImportFrom))}
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for dst in _resolve(node, module, path.name == "__init__.py", known):
                if dst != module:
                    edges.append(Edge(module, dst, str(path.relative_to(ROOT)), node.lineno,
                                      node.lineno in local_lines))
    return edges


def strongly_connected(nodes: list[str], succ: dict[str, list[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in succ.get(v, []):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in nodes:
        if v not in index:
            visit(v)
    return out


def a_cycle(component: list[str], succ: dict[str, list[str]]) -> list[str]:
    """One cycle through the component's first module: the shortest way back (BFS)."""
    inside = set(component)
    start = component[0]
    parent: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in succ.get(v, []):
                if w not in inside:
                    continue
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(parent[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if w not in parent:
                    parent[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"no cycle through {start} in {component}")


def describe(cycle: list[str], by_pair: dict[tuple[str, str], Edge]) -> str:
    steps = [cycle[0]]
    for a, b in itertools.pairwise(cycle):
        e = by_pair[(a, b)]
        steps.append(f"-> {b}  ({e.path}:{e.line}{', not at module level' if e.local else ''})")
    return "\n    ".join(steps)


def test_the_import_graph_is_read():
    # The parser sees what it must: a module-level and a function-local import of the
    # project (a parser that finds nothing would pass the cycle test).
    edges = import_edges()
    pairs = {(e.src, e.dst): e for e in edges}
    assert ("pipeline.graph", "pipeline.messages") in pairs
    assert not pairs[("pipeline.graph", "pipeline.messages")].local
    assert any(e.local for e in edges)
    assert {e.src.split(".")[0] for e in edges} == set(PACKAGES)


def test_relative_and_package_imports_resolve_and_cycles_are_found():
    known = {"p", "p.a", "p.b", "p.sub", "p.sub.c"}

    def resolve(line: str, module: str, is_package: bool = False) -> list[str]:
        return _resolve(ast.parse(line).body[0], module, is_package, known)

    assert resolve("from . import b", "p.a") == ["p.b"]
    assert resolve("from .sub import c, NAME", "p.a") == ["p.sub.c", "p.sub"]
    assert resolve("from .. import a", "p.sub.c") == ["p.a"]
    assert resolve("from . import c", "p.sub", is_package=True) == ["p.sub.c"]
    assert resolve("from p.a import f", "p.b") == ["p.a"]
    assert resolve("import p.sub.c, numpy", "p.b") == ["p.sub.c"]
    succ = {"p.a": ["p.b"], "p.b": ["p.sub.c"], "p.sub.c": ["p.a"], "p.sub": ["p.a"]}
    components = strongly_connected(sorted(known), succ)
    assert components == [["p.a", "p.b", "p.sub.c"]]
    assert a_cycle(components[0], succ) == ["p.a", "p.b", "p.sub.c", "p.a"]


def test_no_import_cycles():
    edges = import_edges()
    succ: dict[str, list[str]] = {}
    by_pair: dict[tuple[str, str], Edge] = {}
    for e in edges:
        if (e.src, e.dst) not in by_pair:
            succ.setdefault(e.src, []).append(e.dst)
            by_pair[(e.src, e.dst)] = e
    cycles = [describe(a_cycle(c, succ), by_pair)
              for c in strongly_connected(sorted(module_files()), succ)]
    assert not cycles, "import cycles:\n  " + "\n  ".join(cycles)


def _allowed(rel: str) -> bool:
    return any(fnmatch.fnmatchcase(rel, pattern) for pattern in OVERSIZED_ALLOWED)


def test_no_module_is_over_the_line_limit():
    over = {}
    for path in module_files().values():
        rel = str(path.relative_to(ROOT))
        lines = len(path.read_text(encoding="utf-8").splitlines())
        if lines > MAX_MODULE_LINES and not _allowed(rel):
            over[rel] = lines
    assert not over, (f"modules over {MAX_MODULE_LINES} lines (split them): "
                      + ", ".join(f"{p} ({n})" for p, n in sorted(over.items())))
