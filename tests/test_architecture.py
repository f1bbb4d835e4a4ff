"""The package's shape: imports point one way, no cycles, no reach-ins, small files.

Layers (each may import only itself and the layers listed for it):
core <- loop <- data / neural <- experiments <- cli; testing and viz beside.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "tisim"

ALLOWED = {
    "core": {"core"},
    "testing": {"core", "testing"},
    "loop": {"core", "loop"},
    "data": {"core", "loop", "data"},
    "neural": {"core", "data", "neural"},
    "viz": {"core", "loop", "viz"},
    "env": {"core", "loop", "neural", "env"},
    "distributed": {"core", "loop", "data", "distributed"},
    "theory": {"core", "theory"},
    "experiments": {"core", "loop", "data", "neural", "viz", "testing", "experiments", "distributed", "theory"},
    "cli": {"core", "loop", "data", "neural", "viz", "experiments", "distributed"},
    "": {"core", "loop", "testing"},  # tisim/__init__.py: the public API
    "_version": set(),
    "errors": set(),
}
#: Upward edges that are allowed, each with its reason.
EXCEPTIONS = {
    # simulate() turns a scenario's kernel.model directory into the neural backend's callable;
    # the import happens only then, so torch stays out of every other run.
    ("tisim.loop.simulate", "tisim.neural.operator"),
}
#: Modules whose import is heavy enough to defer to the function that needs it.
HEAVY = ("torch", "rerun", "safetensors", "gymnasium", "stable_baselines3", "ray", "zarr")


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(parts), path


def _imports(name: str, path: Path):
    """(imported module, is_top_level, imported names, line) for every import of tisim code."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    top = set()
    for node in tree.body:  # module level, including a module-level try/if
        top.add(id(node))
        if isinstance(node, (ast.Try, ast.If)):
            for child in node.body + node.orelse + [s for h in getattr(node, "handlers", []) for s in h.body]:
                top.add(id(child))
    typing_only = {id(child) for node in ast.walk(tree)  # `if TYPE_CHECKING:` imports never run
                   if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING"
                   for child in node.body}
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            if module.split(".")[0] != "tisim":
                yield module, id(node) in top, [a.name for a in node.names], node.lineno, False
                continue
            for alias in node.names:  # `from pkg import module` names a module
                candidate = f"{module}.{alias.name}"
                target = candidate if (PACKAGE.parent / Path(*candidate.split("."))).with_suffix(".py").exists() or (
                    PACKAGE.parent / Path(*candidate.split(".")) / "__init__.py").exists() else module
                yield target, id(node) in top, [alias.name], node.lineno, True
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, id(node) in top, [], node.lineno, alias.name.split(".")[0] == "tisim"


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _graph():
    graph = {}
    for name, path in _modules():
        graph[name] = [(target, top, names, line) for target, top, names, line, ours in _imports(name, path) if ours]
    return graph


def test_no_import_cycle():
    graph = {name: {t for t, *_ in edges if t != name} for name, edges in _graph().items()}
    # a package's __init__ importing its own children is not a cycle of the children
    state, stack, cycles = {}, [], []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for target in sorted(graph.get(node, ())):
            if target == "tisim" or (node.startswith(target + ".")):
                continue  # importing the package root (or one's own package) from inside
            if state.get(target) == 1:
                cycles.append(stack[stack.index(target):] + [target])
            elif target in graph and state.get(target) is None:
                visit(target)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if state.get(node) is None:
            visit(node)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_imports_point_one_way():
    wrong = []
    for name, edges in _graph().items():
        layer = _layer(name)
        for target, _top, _names, line in edges:
            other = _layer(target)
            if target in ("tisim", "tisim._version", "tisim.errors") or other == layer or (name, target) in EXCEPTIONS:
                continue
            if other not in ALLOWED.get(layer, set()):
                wrong.append(f"{name}:{line} imports {target}")
    assert not wrong, "imports against the layering: " + "; ".join(wrong)


def test_no_reach_into_private_names():
    wrong = []
    for name, edges in _graph().items():
        for target, _top, names, line in edges:
            if _layer(target) == _layer(name):
                continue  # a subpackage's private helpers are its own
            for imported in names:
                if imported.startswith("_") and imported != "__version__":
                    wrong.append(f"{name}:{line} imports {target}.{imported}")
                if target.rsplit(".", 1)[-1].startswith("_") and target.rsplit(".", 1)[-1] != "_version":
                    wrong.append(f"{name}:{line} imports private module {target}")
    assert not wrong, "; ".join(wrong)


def test_function_level_imports_only_for_heavy_modules():
    """A deferred import must keep a heavy dependency (torch, rerun, ...) out of an import that does not need it."""
    wrong = []
    for name, path in _modules():
        for target, top, _names, line, ours in _imports(name, path):
            if top or name == "tisim.cli":
                continue  # the CLI defers each command's imports to the command
            if not ours:
                if target.split(".")[0] not in HEAVY:
                    wrong.append(f"{name}:{line} defers {target}")
                continue
            # one of ours: only worth deferring when it (transitively) pulls in a heavy module
            if not _pulls_heavy(target):
                wrong.append(f"{name}:{line} defers tisim module {target}")
    assert not wrong, "; ".join(wrong)


def _pulls_heavy(module: str, seen=None) -> bool:
    seen = set() if seen is None else seen
    if module in seen:
        return False
    seen.add(module)
    path = PACKAGE.parent / Path(*module.split("."))
    path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
    if not path.exists():
        return False
    for target, top, _names, _line, ours in _imports(module, path):
        if not top:
            continue
        if not ours and target.split(".")[0] in HEAVY:
            return True
        if ours and _pulls_heavy(target, seen):
            return True
    return False


@pytest.mark.parametrize("name,path", list(_modules()), ids=[n for n, _ in _modules()])
def test_files_and_functions_are_small(name, path):
    text = path.read_text()
    assert len(text.splitlines()) <= 420, f"{path}: {len(text.splitlines())} lines (split it by role)"
    tree = ast.parse(text)
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            length = node.end_lineno - node.lineno + 1
            doc = ast.get_docstring(node) or ""
            justified = "Long because" in doc
            assert length <= 85 or justified, f"{path}:{node.lineno} {node.name} is {length} lines"


def _private_names_defined(tree: ast.AST) -> set[str]:
    """The private names a module defines: its functions, classes and their methods, module
    globals, the attributes it assigns (``self._x``) and the names it imports."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            names.add(node.attr)
        elif isinstance(node, ast.alias):
            names.add(node.asname or node.name.split(".")[0])
    return {name for name in names if name.startswith("_") and not name.startswith("__")}


def test_no_reach_into_private_members_across_modules():
    """``obj._member`` only on ``self``/``cls``, or for a private name the module itself defines: a
    private name of one tisim module (a class's ``_state``, a helper ``_solve``) is not used from
    another, which asks a public method instead.  (Other packages' private names, such as
    Taichi's internals behind tisim.core.launch, are not tisim's to police here.)"""
    trees = {name: ast.parse(path.read_text()) for name, path in _modules()}
    defined = {name: _private_names_defined(tree) for name, tree in trees.items()}
    wrong = []
    for name, tree in trees.items():
        others = set().union(*(names for module, names in defined.items() if module != name))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Attribute):
                continue
            attr = node.attr
            if not attr.startswith("_") or attr.startswith("__") or attr in defined[name]:
                continue
            if isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"):
                continue
            if attr in others:
                wrong.append(f"{name}:{node.lineno} reaches into .{attr}")
    assert not wrong, "private members used across modules: " + "; ".join(wrong)
