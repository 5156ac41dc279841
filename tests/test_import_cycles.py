"""No import cycle anywhere in the house: read from the import statements, so a module can be read, and
tested, without the modules that use it.

Two graphs, because an import statement is two different facts:
- loading: what Python runs to import a module. Lazy imports inside functions count (they run on first
  use), importing a module runs its parent packages' `__init__` first, and `if TYPE_CHECKING:` imports
  never run;
- reading: what a reader (and mypy) must read to understand a module: every import statement it names,
  `if TYPE_CHECKING:` ones included, and not the parent package, which a module names only by its path.
A package that names its own child's type for mypy (`gaze_prep.sources` and `sources.base`) is thus a
cycle in neither: the child does not read the package, and the package does not load the child.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("gaze_common", "gaze_prep", "gaze_train", "lerobot_policy_gaze")
# Packages whose __init__ must import its own children, and why: their edges into their own subtree are
# left out of the loading graph (a child's load runs that __init__, which imports the child: Python's
# ordinary package case). Every other re-export in an __init__ is a cycle and is refused.
REGISTERING = {
    # lerobot's register_third_party_plugins() imports the distribution by its name only, so importing
    # `lerobot_policy_gaze` must import each policy type's configuration to register it.
    "lerobot_policy_gaze": "configuration_gaze_",
}


def _typing_only(tree: ast.Module) -> set[int]:
    """ids of the import nodes under `if TYPE_CHECKING:` (or `typing.TYPE_CHECKING`)."""
    found: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            found |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    return found


def module_graphs(
    root: Path = ROOT, packages: tuple[str, ...] = PACKAGES
) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """(loading, reading): module -> the project modules it loads / reads (see the module docstring)."""
    files = {}
    for package in packages:
        for path in (root / package).rglob("*.py"):
            parts = path.relative_to(root).with_suffix("").parts
            files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path

    def owner(name: str) -> str | None:  # the project module a dotted name lives in
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    loading: dict[str, set[str]] = {}
    reading: dict[str, set[str]] = {}
    for module, path in files.items():
        tree = ast.parse(path.read_text(), str(path))
        typing_only = _typing_only(tree)
        runs, named = [module.rpartition(".")[0]], []  # the parent package's __init__ runs first
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [f"{node.module}.{alias.name}" for alias in node.names]
            else:
                continue
            named += names
            if id(node) not in typing_only:
                runs += names
        loading[module] = {m for n in runs if (m := owner(n)) and m != module}
        reading[module] = {m for n in named if (m := owner(n)) and m != module}
    for package, children in REGISTERING.items():
        if package in loading:
            own = {m for m in loading[package] if m.startswith(f"{package}.")}
            assert all(m.rpartition(".")[2].startswith(children) for m in own), (package, sorted(own))
            loading[package] -= own
    return loading, reading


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


def edges(graph: dict[str, set[str]], component: set[str]) -> list[str]:
    """A cycle's edges, for the failure message."""
    return [f"{v} -> {w}" for v in sorted(component) for w in sorted(graph[v] & component)]


def test_the_cycle_finder_sees_a_lazy_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]


def test_loading_counts_lazy_imports_and_parents_and_reading_counts_type_only_imports(tmp_path):
    (tmp_path / "p" / "sub").mkdir(parents=True)
    (tmp_path / "p" / "__init__.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from p.base import Base\n"
    )
    (tmp_path / "p" / "base.py").write_text("def later():\n    from p.sub.leaf import x\n")
    (tmp_path / "p" / "sub" / "__init__.py").write_text("from p.sub.leaf import x\n")
    (tmp_path / "p" / "sub" / "leaf.py").write_text("x = 1\n")
    loading, reading = module_graphs(tmp_path, ("p",))
    assert loading == {
        "p": set(),
        "p.base": {"p", "p.sub.leaf"},
        "p.sub": {"p", "p.sub.leaf"},
        "p.sub.leaf": {"p.sub"},
    }
    assert reading == {
        "p": {"p.base"},
        "p.base": {"p.sub.leaf"},
        "p.sub": {"p.sub.leaf"},
        "p.sub.leaf": set(),
    }
    # a package __init__ re-exporting its child is a loading cycle; a type-only import of one is not
    assert cycles(loading) == [{"p.sub", "p.sub.leaf"}] and cycles(reading) == []


def test_no_import_cycle_in_the_house():
    loading, reading = module_graphs()
    assert len(loading) > 90 and {"gaze_train.backbone_registry", "gaze_train.sim.record"} <= loading.keys()
    assert [edges(loading, c) for c in cycles(loading)] == []
    assert [edges(reading, c) for c in cycles(reading)] == []
