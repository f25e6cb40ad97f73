"""No import cycles inside ``psvrl``, counting the imports inside functions too.

A function-local import hides a cycle from Python (the module is complete by the time the
function runs) but not from a reader: ``experiment -> callbacks -> record -> experiment`` was
one. This test builds the graph of every ``import psvrl...`` / ``from psvrl... import`` in the
package's source (module level and nested) and fails on any strongly connected component of
more than one module, naming it. Check by hand with ``python -m pytest tests/test_imports.py``.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "psvrl"


def module_names() -> dict[str, Path]:
    names = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        names[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return names


def import_graph() -> dict[str, set[str]]:
    """Module -> the psvrl modules it imports anywhere in its source (``from X import y``: X, or X.y if a module)."""
    modules = module_names()

    def owner(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative import
                    anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                    base = f"{anchor}.{base}" if base else anchor
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for target in targets:
                found = owner(target) if target.split(".")[0] == "psvrl" else None
                if found and found != module:
                    graph[module].add(found)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    for root, targets in graph.items():
        if root in index:
            continue
        work = [(root, iter(sorted(targets)))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_the_checker_finds_a_cycle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_sees_nested_imports() -> None:
    graph = import_graph()
    # psvrl.train imports the experiment inside main(): a nested import is an edge too
    assert "psvrl.experiment" in graph["psvrl.train"]
    assert "psvrl.envs.plants.quadruple_tank" in graph["psvrl.envs.schedules"]


def test_no_import_cycles_in_psvrl() -> None:
    assert cycles(import_graph()) == []


# The generic layers (issue 28): the transforms, the objectives, the modules and the collectors
# serve every task and name none. A plant module is a plant's physics, its env, its task factory,
# its task module or its controllers.
GENERIC = ("psvrl.envs.transforms", "psvrl.objectives", "psvrl.modules", "psvrl.collectors")
PLANT_PREFIXES = ("psvrl.envs.plants", "psvrl.tasks.", "psvrl.controllers")
PLANT_MODULES = ("psvrl.envs.quadruple_tank", "psvrl.envs.psv", "psvrl.envs.qt_factory", "psvrl.envs.psv_factory")


def is_plant_module(name: str) -> bool:
    return name in PLANT_MODULES or name.startswith(PLANT_PREFIXES)


def reached(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for target in graph[todo.pop()]:
            if target not in seen:
                seen.add(target)
                todo.append(target)
    return seen


def test_generic_layers_import_no_plant_module() -> None:
    graph = import_graph()
    generic = [m for m in graph if m.startswith(GENERIC)]
    assert (
        "psvrl.envs.transforms" in generic
        and "psvrl.objectives.a2c" in generic
        and "psvrl.collectors.factory" in generic
    )
    offending = {m: sorted(t for t in reached(graph, m) if is_plant_module(t)) for m in generic}
    assert {m: t for m, t in offending.items() if t} == {}
    # the checker sees a plant behind a generic-looking module: the env factory of the QT reaches its plant
    assert "psvrl.envs.plants.quadruple_tank" in reached(graph, "psvrl.envs.qt_factory")


def test_importing_the_generic_layers_loads_no_plant_module() -> None:
    """At run time too (an ``importlib`` call is no edge of the graph): a fresh interpreter."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        + "".join(f"import {m}\n" for m in GENERIC)
        + "print('\\n'.join(sorted(m for m in sys.modules if m.startswith('psvrl'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=PACKAGE.parent)
    loaded = out.stdout.split()
    assert "psvrl.envs.transforms" in loaded
    assert [m for m in loaded if is_plant_module(m)] == []
