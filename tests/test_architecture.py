"""The import graph follows the layer order of docs/architecture.md and has no cycles.

Layers, lowest first: the base modules (errors, timezone, progress, grid, db, run, maps), then
ingest -> roads -> known -> forecast -> vin -> maxent -> routing -> evaluation, then simulate,
pipeline, serve and cli on top.
A module may import its own package and anything below its layer, never above. Imports sit at
the top of a module (cli.py alone may defer heavy imports), and no private name crosses modules.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "cabbie"

#: Lowest first; a module's layer is the first entry that is it or a package above it.
LAYERS: list[tuple[str, ...]] = [
    ("cabbie",),  # the package root: __version__ only
    ("cabbie.errors",),
    ("cabbie.timezone", "cabbie.progress"),
    ("cabbie.grid",),
    ("cabbie.db",),
    ("cabbie.run",),
    ("cabbie.specs", "cabbie.stages"),
    ("cabbie.maps",),
    ("cabbie.graph",),
    ("cabbie.ingest",),
    ("cabbie.roads",),
    ("cabbie.known",),
    ("cabbie.forecast",),
    ("cabbie.vin",),
    ("cabbie.maxent",),
    ("cabbie.routing",),
    ("cabbie.evaluation",),
    ("cabbie.simulate",),
    ("cabbie.summary", "cabbie.presets"),
    ("cabbie.pipeline",),
    ("cabbie.live",),
    ("cabbie.serve",),
    ("cabbie.cli", "cabbie.entry"),
]
#: cli.py defers heavy imports; entry.py defers cli itself, to catch Ctrl-C while it loads.
DEFERRED_OK = {"cabbie.cli", "cabbie.entry"}
#: Single deferred imports elsewhere, each with its reason: the ingest loads numba (the text
#: scanner's compiler) only for the formats that need it (tests/test_textscan.py checks that a
#: Parquet ingest never loads it).
DEFERRED_IMPORTS = {("cabbie.ingest.readers", "cabbie.ingest.textscan")}


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, ast.Module]:
    return {_module_name(p): ast.parse(p.read_text()) for p in sorted(SRC.rglob("*.py"))}


def _layer(module: str) -> int:
    for i, names in enumerate(LAYERS):
        for name in names:
            if name == "cabbie" and module != "cabbie":
                continue
            if module == name or module.startswith(name + "."):
                return i
    raise AssertionError(f"{module} is in no layer: add it to LAYERS and docs/architecture.md")


def _imports(tree: ast.Module) -> list[tuple[ast.ImportFrom | ast.Import, bool]]:
    """Return every cabbie import with whether it sits at module level (or under TYPE_CHECKING)."""
    top: set[int] = set()
    for node in tree.body:
        top.add(id(node))
        if isinstance(node, ast.If):  # `if TYPE_CHECKING:` blocks count as top level
            top.update(id(n) for n in ast.walk(node))
    found = []
    for node in ast.walk(tree):
        if (isinstance(node, ast.ImportFrom) and (node.module or "").startswith("cabbie")) or (
            isinstance(node, ast.Import) and any(a.name.startswith("cabbie") for a in node.names)
        ):
            found.append((node, id(node) in top))
    return found


def _targets(node: ast.ImportFrom | ast.Import, known: set[str]) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    # `from cabbie.ingest import schema` imports the module cabbie.ingest.schema
    return [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {
        name: {t for node, _ in _imports(tree) for t in _targets(node, known) if t != name}
        for name, tree in mods.items()
    }


def test_every_module_has_a_layer_and_imports_point_down() -> None:
    wrong = []
    for mod, deps in _graph().items():
        for dep in deps:
            same_package = dep.split(".")[:2] == mod.split(".")[:2]
            if not same_package and _layer(dep) > _layer(mod):
                wrong.append(f"{mod} imports {dep} (a higher layer)")
    assert not wrong, "\n".join(sorted(wrong))


def test_import_graph_is_acyclic() -> None:
    graph = _graph()
    state: dict[str, int] = {}  # 1 = on the stack, 2 = done
    cycles: list[str] = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for dep in sorted(graph.get(node, ())):
            if dep not in graph:
                continue
            if state.get(dep) == 1:
                cycles.append(" -> ".join([*stack[stack.index(dep) :], dep]))
            elif dep not in state:
                visit(dep, [*stack, dep])
        state[node] = 2

    for mod in sorted(graph):
        if mod not in state:
            visit(mod, [mod])
    assert not cycles, "\n".join(cycles)


def test_no_imports_inside_functions() -> None:
    deferred = [
        f"{name}:{node.lineno}"
        for name, tree in _modules().items()
        if name not in DEFERRED_OK
        for node, top in _imports(tree)
        if not top and not any((name, t) in DEFERRED_IMPORTS for t in _targets(node, set()))
    ]
    assert not deferred, "imports inside functions: " + ", ".join(deferred)


def test_no_private_names_across_modules() -> None:
    leaks = [
        f"{name}:{node.lineno} imports {node.module}.{alias.name}"
        for name, tree in _modules().items()
        for node, _ in _imports(tree)
        if isinstance(node, ast.ImportFrom) and node.module != name
        for alias in node.names
        if alias.name.startswith("_") and alias.name != "__version__"
    ]
    assert not leaks, "\n".join(leaks)


def test_the_checks_catch_a_cycle_and_an_upward_import() -> None:
    """The checks above would fail on a broken graph (not only pass on this one)."""
    assert _layer("cabbie.evaluation.job") > _layer("cabbie.vin.train") > _layer("cabbie.maps")
    fake = {"cabbie.a": {"cabbie.b"}, "cabbie.b": {"cabbie.a"}}
    globals_graph = _graph
    try:
        globals()["_graph"] = lambda: fake
        with pytest.raises(AssertionError, match=re.escape("cabbie.a -> cabbie.b -> cabbie.a")):
            test_import_graph_is_acyclic()
        globals()["_graph"] = lambda: {"cabbie.maps": {"cabbie.evaluation.job"}}
        with pytest.raises(AssertionError, match="a higher layer"):
            test_every_module_has_a_layer_and_imports_point_down()
    finally:
        globals()["_graph"] = globals_graph


#: What the command line and the ingest must not pay for at import: `cabbie --help` starts in
#: well under a second, and `cabbie ingest` loads no model stack.
HEAVY = ("torch", "sklearn", "matplotlib")


def _static_closure(module: str) -> set[str]:
    """Return every top-level package imported at module level by ``module`` and, transitively,
    by the cabbie modules it imports at module level (their parent packages included)."""
    mods = _modules()
    seen: set[str] = set()
    third: set[str] = set()
    todo = [module]
    while todo:
        name = todo.pop()
        if name in seen or name not in mods:
            continue
        seen.add(name)
        parts = name.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]  # parent __init__ files
        for node in mods[name].body:
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                targets = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            else:
                continue
            for t in targets:
                if t.startswith("cabbie"):
                    todo.append(t)
                else:
                    third.add(t.split(".")[0])
    return third


@pytest.mark.parametrize("module", ["cabbie.cli", "cabbie.ingest.job"])
def test_the_cli_and_the_ingest_import_no_model_stack(module: str) -> None:
    heavy = sorted(set(HEAVY) & _static_closure(module))
    assert not heavy, f"{module} imports {', '.join(heavy)} at module level (defer it in cli.py)"


def test_the_closure_check_sees_heavy_imports() -> None:
    assert "torch" in _static_closure("cabbie.vin.model")
    assert "torch" in _static_closure("cabbie.evaluation.job")  # through cabbie modules
