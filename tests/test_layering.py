"""The layering of docs/architecture.md holds: every import inside ``src/xvo`` (at module level or in
a function; type-only imports under ``if TYPE_CHECKING:`` are not imports) goes down the layers or
stays inside its own unit, and the only import circles are the ones the page names."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "xvo"

LAYERS = {
    # 1: foundations, 2: the numeric core and the on-disk contract, 3: the four libraries,
    # 4: inference and training, 5: the command line
    "xvo": 1, "config": 1, "fileio": 1, "device": 1, "errors": 1, "constants": 1,
    "layout": 2, "trajectory": 2, "fisher": 2, "geometry": 2,
    "model": 3, "data": 3, "synth": 3, "eval": 3,
    "infer": 4, "stream": 4, "train": 4,
    "cli": 5, "__main__": 5,
}
SIDEWAYS = {("infer", "stream"), ("train", "infer"), ("train", "stream"), ("__main__", "cli")}
"""Imports between two units of one layer above the foundations that the layering allows."""
CIRCLES = {
    frozenset({"xvo.model.encoder", "xvo.model.maskflownet"}),
}
"""The import circles docs/architecture.md explains ("Import circles that stay")."""


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def unit(module: str) -> str:
    """``xvo.model.encoder`` -> ``model``; ``xvo.infer`` -> ``infer``; ``xvo`` -> ``xvo``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def _type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def imported_names(path: Path) -> list[tuple[str, int]]:
    """Every ``xvo`` name ``path`` imports, absolute, with its line (relative imports resolved)."""
    module = module_name(path)
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    found: list[tuple[str, int]] = []

    class Visitor(ast.NodeVisitor):
        def visit_If(self, node: ast.If) -> None:
            for child in (node.orelse if _type_checking(node) else [*node.body, *node.orelse]):
                self.visit(child)

        def visit_Import(self, node: ast.Import) -> None:
            found.extend((a.name, node.lineno) for a in node.names if a.name.split(".")[0] == "xvo")

        def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] == "xvo":
                found.extend((f"{target}.{a.name}", node.lineno) for a in node.names)

    Visitor().visit(ast.parse(path.read_text(), str(path)))
    return found


def import_graph() -> dict[str, dict[str, int]]:
    """module -> {imported module: first line}, over every module of the package."""
    modules = {module_name(p): p for p in SRC.rglob("*.py")}
    graph: dict[str, dict[str, int]] = {m: {} for m in modules}
    for m, path in modules.items():
        for name, line in imported_names(path):
            while name not in modules and "." in name:  # `from .x import f` names x.f: its module is x
                name = name.rsplit(".", 1)[0]
            if name in modules and name != m:
                graph[m].setdefault(name, line)
    return graph


def circles(graph: dict[str, dict[str, int]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[frozenset[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def allowed(a: str, b: str) -> bool:
    ua, ub = unit(a), unit(b)
    if ua == ub:
        return True
    la, lb = LAYERS[ua], LAYERS[ub]
    if la != lb:
        return la > lb
    return la <= 2 or (ua, ub) in SIDEWAYS  # foundations use each other (circles are checked apart)


@pytest.fixture(scope="module")
def graph() -> dict[str, dict[str, int]]:
    return import_graph()


def test_every_module_belongs_to_a_layer(graph):
    assert {unit(m) for m in graph} <= set(LAYERS), sorted({unit(m) for m in graph} - set(LAYERS))


def test_every_import_goes_down_the_layers(graph):
    against = [f"{a} -> {b} (line {line})" for a, targets in graph.items() for b, line in targets.items()
               if not allowed(a, b)]
    assert not against, "imports against docs/architecture.md's layering:\n" + "\n".join(sorted(against))


def test_the_only_import_circles_are_the_documented_ones(graph):
    found = set(circles(graph))
    assert found <= CIRCLES, f"new import circles: {[sorted(c) for c in found - CIRCLES]}"
    assert found == CIRCLES, f"circles gone (update docs/architecture.md and CIRCLES): {[sorted(c) for c in CIRCLES - found]}"


def test_the_graph_sees_function_level_and_skips_type_only_imports(tmp_path, monkeypatch):
    """A regression guard on the checker itself: an import inside a function counts, one under
    ``if TYPE_CHECKING:`` does not, and a relative import resolves to its module."""
    pkg = tmp_path / "xvo"
    (pkg / "eval").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "eval" / "__init__.py").write_text("")
    (pkg / "infer.py").write_text("")
    (pkg / "geometry.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .infer import x\n")
    (pkg / "eval" / "plots.py").write_text("def f():\n    from ..infer import predict\n    from ..geometry import g\n")
    monkeypatch.setattr(__import__(__name__), "SRC", pkg)
    g = import_graph()
    assert g["xvo.eval.plots"] == {"xvo.infer": 2, "xvo.geometry": 3}
    assert g["xvo.geometry"] == {}
    assert not allowed("xvo.eval.plots", "xvo.infer") and allowed("xvo.eval.plots", "xvo.geometry")


MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 60


def test_no_source_file_or_function_outgrows_an_afternoons_reading():
    """A newcomer reads the package in an afternoon: no module over 600 lines, no function (its
    docstring included) over 60."""
    files, functions = [], []
    for path in SRC.rglob("*.py"):
        text = path.read_text()
        if text.count("\n") > MAX_FILE_LINES:
            files.append(f"{path.relative_to(SRC)}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    functions.append(f"{path.relative_to(SRC)}:{node.lineno} {node.name}: {length} lines")
    assert not files and not functions, "\n".join(files + functions)
