"""The import graph of the whole tree has no cycle, lazy function-level imports included (a lazy
import is a cycle waiting for someone to move it to the top of the file)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"jaxhand": ROOT / "jaxhand", "jaxhand.fitting": ROOT / "fitting", "jaxhand.render": ROOT / "render"}


def _modules() -> dict[str, tuple[list[Path], bool]]:
    """Module name -> (its files, is a package), for every .py file of the three packages. A
    package's ``__init__.pyi`` counts as part of it: ``lazy_loader.attach_stub`` imports the
    names the stub lists when they are first used."""
    out: dict[str, tuple[list[Path], bool]] = {}
    for package, folder in PACKAGES.items():
        for path in sorted([*folder.rglob("*.py"), *folder.rglob("__init__.pyi")]):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if "frontend" in parts or "node_modules" in parts:
                continue
            is_init = parts[-1] == "__init__"
            if is_init:
                parts = parts[:-1]
            name = ".".join([package, *parts])
            out.setdefault(name, ([], is_init))[0].append(path)
    return out


def _owner(name: str, modules) -> str | None:
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def import_graph() -> dict[str, set[str]]:
    """Module -> the modules of the tree it imports anywhere in its file (top level, inside
    functions, inside try blocks; ``from pkg import name`` points at ``pkg.name`` when that is a
    module, else at ``pkg``). The implicit import of a module's parent packages is not an edge
    (Python runs a package's ``__init__`` before its modules; that order cannot loop)."""
    modules = _modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, (paths, is_init) in modules.items():
        tree = ast.Module(body=[stmt for p in paths for stmt in ast.parse(p.read_text()).body], type_ignores=[])
        skip = set()  # inside `if TYPE_CHECKING:` (never executed)
        for node in ast.walk(tree):
            if isinstance(node, ast.If) and ast.unparse(node.test).endswith("TYPE_CHECKING"):
                for stmt in node.body:
                    skip.update(ast.walk(stmt))
        base = name if is_init else name.rpartition(".")[0]
        for node in ast.walk(tree):
            if not isinstance(node, ast.Import | ast.ImportFrom) or node in skip:
                continue
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                if node.level:
                    pkg = base.split(".")
                    pkg = pkg[: len(pkg) - (node.level - 1)]
                    target = ".".join(pkg + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                targets = [f"{target}.{a.name}" if f"{target}.{a.name}" in modules else target for a in node.names]
            for t in targets:
                owner = _owner(t, modules)
                if owner is not None and owner != name:
                    graph[name].add(owner)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of `graph` as a list of nodes (first == last), or None (iterative DFS)."""
    state = dict.fromkeys(graph, 0)  # 0 new, 1 on the stack, 2 done
    for start in sorted(graph):
        if state[start]:
            continue
        stack = [(start, iter(sorted(graph[start])))]
        path = [start]
        state[start] = 1
        while stack:
            node, children = stack[-1]
            for child in children:
                if state[child] == 1:
                    return path[path.index(child):] + [child]
                if state[child] == 0:
                    state[child] = 1
                    path.append(child)
                    stack.append((child, iter(sorted(graph[child]))))
                    break
            else:
                state[node] = 2
                path.pop()
                stack.pop()
    return None


def test_the_checker_finds_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None
    assert find_cycle({"a": {"a"}}) == ["a", "a"]


def test_the_graph_sees_lazy_imports():
    graph = import_graph()
    # hand.py imports the range-scan pipeline only inside functions
    assert "jaxhand.scan" in graph["jaxhand.hand"]
    assert "jaxhand.gltf" in graph["jaxhand.skeleton"]
    assert {"jaxhand.hand", "jaxhand.kinematics"} <= graph["jaxhand"]


def test_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_core_imports_neither_fitting_nor_render_and_fitting_never_render():
    graph = import_graph()
    bad = [
        f"{m} -> {t}"
        for m, targets in graph.items()
        for t in targets
        if (not m.startswith(("jaxhand.fitting", "jaxhand.render")) and t.startswith(("jaxhand.fitting", "jaxhand.render")))
        or (m.startswith("jaxhand.fitting") and t.startswith("jaxhand.render"))
    ]
    assert not bad, bad
