"""The package layout stays a layering: no import cycle between the sub-packages of
``reconvla_ur5``, and no library module imports the command modules (``jobs``).

Read from the source with ``ast`` (every ``import`` anywhere in a module, the lazy ones inside
functions too), so a cycle hidden behind a function-level import counts as well."""

import ast
from collections import defaultdict
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "reconvla_ur5"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path) -> set[str]:
    """Every ``reconvla_ur5`` module that ``path`` imports, relative imports resolved."""
    here = module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            target = ".".join(base + ([node.module] if node.module else []))
            out.add(target)
            out.update(f"{target}.{a.name}" for a in node.names)  # `from pkg import module`
    return {m for m in out if m.split(".")[0] == "reconvla_ur5"}


def unit(module: str) -> str:
    """The layer a module belongs to: its sub-package, or the top-level module itself."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def package_graph() -> dict[str, set[str]]:
    known = {module_name(p) for p in PACKAGE.rglob("*.py")}
    graph = defaultdict(set)
    for path in PACKAGE.rglob("*.py"):
        src = unit(module_name(path))
        for target in imported_modules(path) & known:
            if unit(target) != src:
                graph[src].add(unit(target))
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a path ``[a, b, ..., a]``, or ``None``."""
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        state[node] = "done"
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_cycle_finder_finds_a_planted_cycle_and_passes_a_layering():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"jobs": {"control", "panel"}, "panel": {"control"}, "control": {"robot"}}) is None


def test_relative_and_lazy_imports_are_read():
    graph = package_graph()
    # control.episode imports envs.task_env inside a function; jobs import control at module level
    assert "envs" in graph["control"] and "control" in graph["jobs"]


def test_no_import_cycle_between_packages():
    cycle = find_cycle(package_graph())
    assert cycle is None, "import cycle between packages: " + " -> ".join(cycle)


def test_the_library_never_imports_the_command_modules():
    offenders = sorted(module_name(p) for p in PACKAGE.rglob("*.py")
                       if unit(module_name(p)) != "jobs"
                       and any(unit(m) == "jobs" for m in imported_modules(p)))
    assert offenders == [], f"library modules importing reconvla_ur5.jobs: {offenders}"


def test_command_line_entry_points_live_in_jobs_only():
    """``main`` functions and ``__main__`` blocks belong to the command modules (and cli.py)."""
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        if unit(module_name(path)) in ("jobs", "cli"):
            continue
        tree = ast.parse(path.read_text())
        for node in tree.body:
            if isinstance(node, ast.FunctionDef) and node.name == "main":
                offenders.append(f"{module_name(path)}.main")
            if isinstance(node, ast.If) and "__main__" in ast.dump(node.test):
                offenders.append(f"{module_name(path)}: __main__ block")
    assert offenders == [], f"command-line entry points outside reconvla_ur5.jobs: {offenders}"
