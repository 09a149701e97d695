"""The package's import graph: no cycles, and every import points down the layers (issue 38, item 2).

Every module of ``src/pdgp`` is parsed with :mod:`ast` (nothing is imported); every import of a
``pdgp`` module counts, at module level and inside functions alike (an import inside a function
still makes the module depend on the other one). Only ``if TYPE_CHECKING:`` blocks are skipped.
``import pdgp`` / ``from pdgp import __version__`` is an import of the package's ``__init__``, which
itself imports only :mod:`pdgp.errors` (its public names are loaded on first use).

The layers, bottom to top (a module may import its own layer and any layer below it, never one
above; within a layer the cycle check alone applies). A module's layer is its folder's
(:data:`FOLDERS`); the top-level modules and the one exception are named in :data:`MODULES`:

0. **base**: ``pdgp`` (the package), ``errors``, ``names``, ``_xla``, ``jax_cache``, and
   ``kernels.registry`` (the kernel names, read without importing JAX)
1. **physics and data**: ``physics/`` (robot, urdf, rigid_body, friction, sim, trajectories,
   sensor_log), ``data/`` (dataset, log_import)
2. **GP machinery and kernels**: ``gp/`` (exact, objective, posterior, operators, subset, sparse),
   ``kernels/``
3. **constraints**: ``constraints/``
4. **models**: ``models/`` (gp_estimator, gp_training, model_io, loader, ``greybox/``, ``delan/``)
5. **pipeline**: ``experiments/`` (config, protocol, evaluation, control, report)
6. **cli**: ``cli/``
7. **docs**: ``docs`` (the generated pages: it renders the CLI's own parser into docs/cli.md, so it
   sits above the CLI)

Nothing outside ``pdgp.cli`` but ``pdgp.docs`` imports the CLI, and nothing below the CLI imports
``pdgp.experiments.protocol``: both follow from the layers and are checked on their own too. A new
top-level module must be given a layer in MODULES, a new folder one in FOLDERS (the test fails on a
module it does not know), which is the point: its place in the architecture is decided once, in
one table.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "pdgp"

#: a subpackage's layer: every module in ``src/pdgp/<folder>/`` has it (the layer is read off the tree)
FOLDERS = {
    "physics": 1, "data": 1,
    "gp": 2, "kernels": 2,
    "constraints": 3,
    "models": 4,
    "experiments": 5,
    "cli": 6,
}
#: the top-level modules (base, and the docs above the CLI) and the one exception to its folder's layer
MODULES = {
    "pdgp": 0, "pdgp.errors": 0, "pdgp.names": 0, "pdgp._xla": 0, "pdgp.jax_cache": 0,
    "pdgp.kernels.registry": 0,  # the kernel names, read by names.py and the CLI without importing JAX
    "pdgp.docs": 7,
}
LAYER_NAMES = ("base", "physics and data", "GP machinery and kernels", "constraints", "models", "pipeline",
               "cli", "docs")


def modules() -> dict[str, tuple[Path, bool]]:
    """Module name → (file, is a package's __init__) for every .py file under src/pdgp."""
    out = {}
    for path in sorted(SRC.rglob("*.py")):
        parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        out[".".join(parts)] = (path, is_pkg)
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST):
    """Every Import / ImportFrom node, at any depth, outside ``if TYPE_CHECKING:`` blocks."""
    stack = [tree]
    while stack:
        node = stack.pop()
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                stack.extend(child.orelse)
                continue
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                yield child
            stack.append(child)


def import_graph() -> dict[str, dict[str, int]]:
    """Module → {imported pdgp module: line of the first such import}."""
    mods = modules()

    def owner(name: str) -> str | None:  # the module a dotted name lives in
        while name:
            if name in mods:
                return name
            name = name.rpartition(".")[0]
        return None

    graph = {}
    for name, (path, is_pkg) in mods.items():
        package = name if is_pkg else name.rpartition(".")[0]
        edges: dict[str, int] = {}
        for node in _imports(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    module = ".".join(base + ([node.module] if node.module else []))
                else:
                    module = node.module or ""
                # `from pdgp.gp import exact` imports the module pdgp.gp.exact; `from pdgp.x import f`, pdgp.x
                targets = [f"{module}.{a.name}" if f"{module}.{a.name}" in mods else module for a in node.names]
            for target in targets:
                if target == "pdgp" or target.startswith("pdgp."):
                    dep = owner(target)
                    if dep is not None and dep != name:
                        edges.setdefault(dep, node.lineno)
        graph[name] = edges
    return graph


def layer_of(module: str) -> int | None:
    """The layer of a module: its own entry in MODULES, else its folder's in FOLDERS, else None."""
    if module in MODULES:
        return MODULES[module]
    parts = module.split(".")
    return FOLDERS.get(parts[1]) if len(parts) > 1 and parts[0] == "pdgp" else None


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
    """One import cycle [a, b, ..., a], or None (depth-first search, colouring)."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for dep in sorted(graph.get(node, {})):
            if state.get(dep) == 1:
                return stack[stack.index(dep):] + [dep]
            if dep not in state:
                found = visit(dep)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


GRAPH = import_graph()


def test_the_graph_sees_the_imports_it_must():
    """The parser finds known edges: module level, inside a function, relative and `from pdgp.x import m`."""
    assert "pdgp.errors" in GRAPH["pdgp.gp.exact"]  # module level
    assert "pdgp.models.gp_estimator" in GRAPH["pdgp.cli.fit_commands"]  # inside a function (commands import lazily)
    assert "pdgp.constraints.api" in GRAPH["pdgp.constraints"]  # relative, from a package's __init__
    assert "pdgp.gp.operators" in GRAPH["pdgp.kernels.base"]  # `from pdgp.gp import operators`
    assert len(GRAPH) == len(modules()) > 40


def test_no_import_cycle():
    cycle = find_cycle(GRAPH)
    assert cycle is None, "import cycle: " + " -> ".join(
        f"{a} (line {GRAPH[a][b]})" for a, b in zip(cycle, cycle[1:])) + f" -> {cycle[-1]}"


def test_every_module_has_a_layer():
    unknown = sorted(m for m in GRAPH if layer_of(m) is None)
    assert not unknown, f"modules without a layer in tests/test_architecture.py (FOLDERS or MODULES): {unknown}"


def test_no_upward_import():
    upward = []
    for module, deps in GRAPH.items():
        lm = layer_of(module)
        for dep, line in deps.items():
            ld = layer_of(dep)
            if lm is not None and ld is not None and ld > lm:
                upward.append(f"{module} ({LAYER_NAMES[lm]}) imports {dep} ({LAYER_NAMES[ld]}) at line {line}")
    assert not upward, "upward imports:\n" + "\n".join(upward)


def test_only_the_docs_import_the_cli():
    def in_cli(m):
        return m == "pdgp.cli" or m.startswith("pdgp.cli.")

    importers = sorted(m for m, deps in GRAPH.items() if not in_cli(m) and any(in_cli(d) for d in deps))
    assert importers == ["pdgp.docs"], f"the CLI is imported by {importers}"


def test_nothing_below_the_pipeline_imports_experiments():
    importers = sorted(m for m, deps in GRAPH.items() if "pdgp.experiments.protocol" in deps)
    assert all(m == "pdgp.docs" or m == "pdgp.cli" or m.startswith("pdgp.cli.") for m in importers), (
        f"pdgp.experiments.protocol is imported by {importers}")


def test_the_checks_catch_a_cycle_and_an_upward_import():
    """The checks themselves, on a made-up graph: they are not vacuous."""
    assert find_cycle({"a": {"b": 1}, "b": {"c": 2}, "c": {"a": 3}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b": 1}, "b": {}}) is None
    assert layer_of("pdgp.kernels.lip") == 2 and layer_of("pdgp.docs") == 7 and layer_of("pdgp.nothing") is None


def test_no_lazy_package_attribute_is_shadowed_by_a_submodule():
    """A package's lazily imported names (its ``_LAZY`` table) must not be submodule names:
    importing the submodule binds the package attribute to the module, and the lazy name (e.g.
    the function ``pdgp.kernels.features``) then depends on import order."""
    import importlib

    clashes = []
    for init in SRC.rglob("__init__.py"):
        package = "pdgp" + "".join("." + p for p in init.parent.relative_to(SRC).parts)
        lazy = getattr(importlib.import_module(package), "_LAZY", {})
        submodules = {p.stem for p in init.parent.glob("*.py")} | {p.name for p in init.parent.iterdir() if p.is_dir()}
        clashes += [f"{package}.{name}" for name in lazy if name in submodules]
    assert not clashes, f"lazy names that are also submodules: {clashes}"
