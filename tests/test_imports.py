"""The package's import graph, read from the source (imports inside functions included,
``if TYPE_CHECKING:`` blocks excluded): no circle, and no module imports a higher layer."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "case_rl"
# lowest first; a module may import its own layer and those below it
LAYERS = [["case_rl.errors", "case_rl.validation"], ["case_rl.config"],
          ["case_rl.core", "case_rl.models", "case_rl.data"], ["case_rl.envs"],
          ["case_rl.agents"], ["case_rl.algos"], ["case_rl.training"],
          ["case_rl.experiments", "case_rl.deploy"], ["case_rl.cli"]]


def _modules() -> dict[str, Path]:
    out = {}
    for f in SRC.rglob("*.py"):
        name = ".".join(("case_rl", *f.relative_to(SRC).with_suffix("").parts))
        out[name.removesuffix(".__init__")] = f
    return out


def _imports(path: Path, modules) -> set[str]:
    found: set[str] = set()

    class Visitor(ast.NodeVisitor):
        def visit_If(self, node):
            t = node.test
            if getattr(t, "id", None) == "TYPE_CHECKING" or \
                    getattr(t, "attr", None) == "TYPE_CHECKING":
                for n in node.orelse:
                    self.visit(n)
                return
            self.generic_visit(node)

        def visit_Import(self, node):
            found.update(a.name for a in node.names)

        def visit_ImportFrom(self, node):
            if node.module:
                found.add(node.module)
                found.update(f"{node.module}.{a.name}" for a in node.names)

    Visitor().visit(ast.parse(path.read_text()))
    deps = set()
    for m in (m for m in found if m in modules):
        parts = m.split(".")
        # importing a.b.c runs the package a.b's __init__ first
        deps.update(".".join(parts[:i]) for i in range(2, len(parts) + 1))
    return {d for d in deps if d in modules}


def import_graph() -> dict[str, set[str]]:
    modules = _modules()
    return {m: {d for d in _imports(f, modules)
                if d != m and not m.startswith(d + ".")}  # a package's own __init__
            for m, f in modules.items()}


def _layer(module: str) -> int | None:
    return max((i for i, group in enumerate(LAYERS) for p in group
                if module == p or module.startswith(p + ".")), default=None)


def _cycle(graph) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the path, 2: done
    path: list[str] = []

    def visit(m):
        state[m] = 1
        path.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                return path[path.index(d):] + [d]
            if d not in state and (found := visit(d)):
                return found
        state[m] = 2
        path.pop()
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_the_checks_see_a_circle_and_an_upward_import():
    # the checks themselves, on a hand-built graph
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
    assert _layer("case_rl.core.returns") < _layer("case_rl.agents.case.agent")


def test_no_import_circle():
    assert _cycle(import_graph()) is None


def test_no_module_imports_a_higher_layer():
    graph = import_graph()
    up = [(m, d) for m, deps in graph.items() for d in deps
          if _layer(m) is not None and _layer(d) is not None and _layer(d) > _layer(m)]
    assert up == [], up
    # every module is in a layer (a new top-level module needs its place above)
    assert [m for m in graph if m != "case_rl" and _layer(m) is None] == []
