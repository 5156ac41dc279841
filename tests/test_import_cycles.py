"""No import cycle runs through evaluation or simulation: read from the import statements (lazy imports
inside functions count too, and importing a module counts as importing its parent packages), so a
module can be read, and tested, without the modules that use it."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("gaze_common", "gaze_prep", "gaze_train", "lerobot_policy_gaze")
CHECKED = ("gaze_train.evaluation", "gaze_train.sim", "gaze_train.splits", "gaze_train.report")


def module_graph() -> dict[str, set[str]]:
    """module -> the project modules its import statements name."""
    files = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path

    def owner(name: str) -> str | None:  # the project module a dotted name lives in
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        names = [module.rpartition(".")[0]]  # the parent package's __init__ runs first
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names += [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names += [f"{node.module}.{alias.name}" for alias in node.names]
        graph[module] = {m for n in names if (m := owner(n)) and m != module}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components with more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while (w := stack.pop()) != v:
                component.add(w)
            if component:
                found.append(component | {v})

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_sees_a_lazy_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]


def test_no_import_cycle_runs_through_evaluation_or_simulation():
    graph = module_graph()
    through = [sorted(c) for c in cycles(graph) if any(m.startswith(CHECKED) for m in c)]
    assert through == []
    assert len(graph) > 90 and {"gaze_train.sim.record", "gaze_train.splits"} <= graph.keys()
