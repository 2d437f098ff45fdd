"""The project's own import graph: no module imports itself back through others, the dependencies point down
(run_plumbing.py knows nothing of CARL; carl.py imports carl_run.py, the front door above it, only inside the
functions that hand over to it), and tabular/ (the exact checks on finite CMDPs) stands on numpy alone."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROJECT = {path.stem: path for path in ROOT.glob("*.py")} | {
    f"tabular.{path.stem}": path for path in (ROOT / "tabular").glob("*.py")}


def imported_modules(path: Path) -> set[str]:
    """Every module an import statement in the file names, at any depth (imports inside functions count)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{alias.name}" for alias in node.names}  # from tabular import cli
    return names


def module_level_imports(path: Path) -> set[str]:
    """The modules the file imports when it is imported: not inside a function or class, nor under
    `if __name__ == "__main__":`."""
    def is_main_guard(node: ast.AST) -> bool:
        return isinstance(node, ast.If) and "__main__" in ast.unparse(node.test)

    names, todo = set(), list(ast.parse(path.read_text()).body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) or is_main_guard(node):
            continue
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
        else:
            todo.extend(ast.iter_child_nodes(node))
    return names


def project_imports(path: Path) -> set[str]:
    return {name for name in imported_modules(path) if name in PROJECT} - {"tabular.__init__"}


# the one import up the graph: carl.main, carl.parse_args and carl.load_policy hand over to the front door above
# carl.py, which imports carl.py; inside those functions, so importing carl.py does not import carl_run.py
UPWARD = {("carl", "carl_run")}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of the directed graph as a path that ends where it starts, or None."""
    state: dict[str, str] = {}

    def visit(node: str, trail: list[str]) -> list[str] | None:
        state[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return trail[trail.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt, trail + [nxt])):
                return cycle
        state[node] = "done"
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start, [start])):
            return cycle
    return None


def test_cycle_finder_finds_a_planted_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_the_project_has_no_import_cycle():
    graph = {name: project_imports(path) - {name} for name, path in PROJECT.items()}
    assert graph["carl"] and graph["collect"], "the graph should see carl's and collect's imports"
    graph = {name: {module for module in modules if (name, module) not in UPWARD} for name, modules in graph.items()}
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))


def test_the_dependencies_point_down_from_the_front_door_to_the_method_to_the_plumbing():
    assert not project_imports(PROJECT["run_plumbing"]) & {"carl", "carl_run"}, "run_plumbing.py knows nothing of CARL"
    assert "run_plumbing" in module_level_imports(PROJECT["carl"])
    assert "carl_run" not in module_level_imports(PROJECT["carl"]), "carl.py imports carl_run.py only when handing over"
    assert {"carl", "run_plumbing"} <= module_level_imports(PROJECT["carl_run"])
    assert "carl_run" in project_imports(PROJECT["carl"]), "carl.main and carl.load_policy hand over to carl_run.py"


def test_tabular_imports_neither_torch_nor_h5py_nor_the_rest_of_the_project():
    outside = {name for name in PROJECT if not name.startswith("tabular")}
    for name, path in PROJECT.items():
        if name.startswith("tabular"):
            roots = {module.split(".")[0] for module in imported_modules(path)}
            assert not roots & ({"torch", "h5py"} | outside), (name, roots & ({"torch", "h5py"} | outside))
