"""The suite's shape: no import cycles between its modules, and controllers named only by the registry."""
from __future__ import annotations

import ast
from pathlib import Path

from experiments.config import ExperimentConfig
from experiments.registry import CONTROLLERS, LEARNED

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sumo_bridge", "aim", "dt", "experiments", "networks")


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).glob("*.py")):
            out[package if path.stem == "__init__" else f"{package}.{path.stem}"] = path
    return out


def _runtime_nodes(tree: ast.AST):
    """Every node but those under `if TYPE_CHECKING:` (imports for annotations only, never executed)."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            continue
        yield node
        yield from _runtime_nodes(node)


def import_graph() -> dict[str, set[str]]:
    """Module -> the suite's modules it imports, at the top or inside a function."""
    modules = _modules()
    graph = {}
    for name, path in modules.items():
        deps = set()
        for node in _runtime_nodes(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                deps |= {f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                         for a in node.names}
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names}
        graph[name] = {d for d in deps if d in modules and d != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Each import cycle, as the path that closes it (depth-first search)."""
    found, state = [], {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = "open"
        for dep in sorted(graph[node]):
            if state.get(dep) == "open":
                found.append(path[path.index(dep):] + [dep])
            elif dep not in state:
                visit(dep, path + [dep])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    return found


def test_cycles_finds_a_planted_one():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_of_the_suite_imports_one_that_imports_it_back():
    graph = import_graph()
    assert len(graph) > 30 and "experiments.report" in graph["experiments.run"]
    assert cycles(graph) == []


def _section_collection(node: ast.AST, sections: set[str]) -> set[int]:
    """Ids of string constants that name config sections as a group (a dict's keys or a tuple's items)."""
    items = node.keys if isinstance(node, ast.Dict) else getattr(node, "elts", None)
    if not items or not all(isinstance(i, ast.Constant) and i.value in sections for i in items):
        return set()
    return {id(i) for i in items}


def controller_literals(path: Path) -> list[tuple[int, str]]:
    """(line, name) of every string constant that is a controller name; a config section's name (the
    `aim:` section shares AIM's) counts only outside a collection of section names."""
    names = {*CONTROLLERS, LEARNED} | {f"{n}+filter" for n in (*CONTROLLERS, LEARNED)}
    sections = {f for f in ExperimentConfig.__dataclass_fields__}
    tree = ast.parse(path.read_text())
    grouped = set().union(*(_section_collection(n, sections) for n in ast.walk(tree)))
    return [(n.lineno, n.value) for n in ast.walk(tree)
            if isinstance(n, ast.Constant) and n.value in names and id(n) not in grouped]


def test_controller_literals_are_found(tmp_path):
    planted = tmp_path / "planted.py"
    planted.write_text('SECTIONS = ("aim", "env")\nKEYS = {"aim": 1}\nif name == "aim":\n    make("dt+filter")\n')
    assert controller_literals(planted) == [(3, "aim"), (4, "dt+filter")]


def test_no_controller_is_named_in_experiments_outside_the_registry():
    hits = {path.name: controller_literals(path) for path in sorted((ROOT / "experiments").glob("*.py"))
            if path.name != "registry.py"}
    assert {name: found for name, found in hits.items() if found} == {}
