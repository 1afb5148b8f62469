"""Print offshift's intra-package import graph, its cycles, and check the data layer's floor.

    python scripts/import_graph.py                      # this checkout's offshift/
    python scripts/import_graph.py --root /path/offshift  # another tree (e.g. an older snapshot)
    python scripts/import_graph.py --check              # exit 1 if a rule below is broken

Every ``import`` / ``from ... import`` of an offshift module is found with :mod:`ast`, at
module level (run when the module is imported; class bodies included) or inside a function
(run when it is called; marked ``*``). ``from pkg import name`` counts as an import of
``pkg.name`` when that is a module, else of ``pkg``; relative imports are resolved. Imports
under ``if TYPE_CHECKING:`` never run and are left out. Not seen: imports by computed name
(``importlib.import_module(variable)``, e.g. the lazy API of ``offshift/__init__.py``).

Rules (``--check``; ``tests/test_layers.py`` asserts the same):

1. **Data layer**: no module of ``offshift/data`` imports anything above it, at module or
   function level. It may import ``offshift.data.*`` and the standard-library-only basement
   (:data:`BASEMENT`), and the basement imports only itself.
2. **No import cycle**, counting function-level imports too. A module-level cycle makes the
   result depend on which module is imported first; a function-level one does not fail at
   import, but it is still two modules that need each other -- an arrow that runs back up,
   the sign of a piece on the wrong floor (the cycle issue 13 names, ``data/cards.py`` <->
   ``data/minari_io.py``, was function-level on both sides). Both kinds are listed apart.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from dataclasses import dataclass
from pathlib import Path

PACKAGE = "offshift"
DATA = "offshift.data"
BASEMENT = frozenset({"offshift", "offshift.errors", "offshift.atomic", "offshift._resources"})
"""Below the data layer: the package root (``__version__``, a lazy API that imports nothing at
import time), the exception types, atomic file writes and where the shipped data lives."""


@dataclass(frozen=True)
class Edge:
    source: str
    target: str
    line: int
    function_level: bool


def module_name(root: Path, path: Path) -> str:
    parts = [PACKAGE, *path.relative_to(root).with_suffix("").parts]
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


class _Imports(ast.NodeVisitor):
    def __init__(self, module: str, is_package: bool, modules: set[str]) -> None:
        self.module, self.is_package, self.modules = module, is_package, modules
        self.depth = 0  # > 0 inside a function body
        self.edges: list[Edge] = []

    def _add(self, target: str, node: ast.stmt) -> None:
        if target == PACKAGE or target.startswith(PACKAGE + "."):
            while target not in self.modules and "." in target:  # offshift.x.name -> offshift.x
                target = target.rpartition(".")[0]
            if target != self.module:
                self.edges.append(Edge(self.module, target, node.lineno, self.depth > 0))

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(alias.name, node)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            base = self.module.split(".")
            if not self.is_package:
                base = base[:-1]
            base = base[: len(base) - (node.level - 1)]
            pkg = ".".join(base + ([node.module] if node.module else []))
        else:
            pkg = node.module or ""
        for alias in node.names:
            candidate = f"{pkg}.{alias.name}"
            self._add(candidate if candidate in self.modules else pkg, node)

    def visit_If(self, node: ast.If) -> None:
        if _is_type_checking(node.test):
            for child in node.orelse:
                self.visit(child)
            return
        self.generic_visit(node)

    def _function(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function


def collect(root: Path) -> tuple[dict[str, Path], list[Edge]]:
    """Every module under ``root`` (the ``offshift`` folder) and every intra-package import edge."""
    files = {module_name(root, p): p for p in sorted(root.rglob("*.py")) if "__pycache__" not in p.parts}
    modules = set(files)
    edges: list[Edge] = []
    for name, path in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        visitor = _Imports(name, path.name == "__init__.py", modules)
        visitor.visit(tree)
        edges += visitor.edges
    return files, edges


def graph(edges: list[Edge], *, module_level_only: bool) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for e in edges:
        if not (module_level_only and e.function_level):
            out.setdefault(e.source, set()).add(e.target)
    return out


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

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
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    nodes = sorted(set(g) | {w for ws in g.values() for w in ws})
    for v in nodes:
        if v not in index:
            visit(v)
    return sorted(out)


def in_data(module: str) -> bool:
    return module == DATA or module.startswith(DATA + ".")


def layer_violations(edges: list[Edge]) -> list[Edge]:
    """Rule 1: imports from the data layer to anything above it, and from the basement upwards."""
    bad = []
    for e in edges:
        data_up = in_data(e.source) and not (in_data(e.target) or e.target in BASEMENT)
        basement_up = e.source in BASEMENT and e.source != PACKAGE and e.target not in BASEMENT
        if data_up or basement_up:
            bad.append(e)
    return bad


def report(root: Path) -> tuple[str, bool]:
    """The printed report and whether every rule holds."""
    files, edges = collect(root)
    lines = [f"import graph of {root} ({len(files)} modules; * = inside a function)"]
    by_source: dict[str, dict[str, bool]] = {}
    for e in edges:
        # a target imported at module level anywhere in the source counts as module level
        seen = by_source.setdefault(e.source, {})
        seen[e.target] = seen.get(e.target, True) and e.function_level
    for module in sorted(files):
        targets = by_source.get(module, {})
        shown = ", ".join(t.removeprefix(PACKAGE + ".") + ("*" if fn else "") for t, fn in sorted(targets.items()))
        lines.append(f"  {module.removeprefix(PACKAGE + '.') or PACKAGE:<24} "
                     f"{len(files[module].read_text().splitlines()):>5}  -> {shown or '-'}")
    module_cycles = cycles(graph(edges, module_level_only=True))
    all_cycles = cycles(graph(edges, module_level_only=False))
    lines.append(f"cycles among module-level imports: {len(module_cycles)}")
    lines += [f"  {' <-> '.join(c)}" for c in module_cycles]
    lines.append(f"cycles counting function-level imports too: {len(all_cycles)}")
    lines += [f"  {' <-> '.join(c)}" for c in all_cycles]
    bad = layer_violations(edges)
    lines.append(f"data layer / basement importing above itself: {len(bad)}")
    lines += [f"  {e.source} -> {e.target} (line {e.line}{', in a function' if e.function_level else ''})" for e in bad]
    return "\n".join(lines), not bad and not all_cycles


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1] / PACKAGE,
                        help="the offshift package folder to read (default: this checkout's)")
    parser.add_argument("--check", action="store_true", help="exit 1 when a rule is broken")
    parser.add_argument("--json", action="store_true", help="print the edges as JSON instead")
    args = parser.parse_args(argv)
    if not (args.root / "__init__.py").is_file():
        print(f"import_graph: {args.root} is not a package folder (no __init__.py)", file=sys.stderr)
        return 2
    if args.json:
        _, edges = collect(args.root)
        print(json.dumps([e.__dict__ for e in edges], indent=1))
        return 0
    text, ok = report(args.root)
    print(text)
    return 1 if args.check and not ok else 0


if __name__ == "__main__":
    sys.exit(main())
