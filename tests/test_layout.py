"""The package's layout rules, checked on its source: one helper per piece of
infrastructure, only public APIs of dependencies, the controller free of mujoco, and
imports that only point down the layers, with no circle."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import jaxwbc

PACKAGE = Path(jaxwbc.__file__).resolve().parent
SOURCES = {path.relative_to(PACKAGE).as_posix(): path.read_text() for path in PACKAGE.rglob("*.py")}


def _users(pattern: str) -> set[str]:
    return {name for name, text in SOURCES.items() if re.search(pattern, text)}


def test_every_durable_write_goes_through_one_helper():
    assert _users(r"os\.replace|os\.fsync|\.replace\(path\)") == {"files.py"}
    assert _users(r"\.write_text\(|\.write_bytes\(|np\.savez") <= {"files.py"}


def test_user_files_are_parsed_in_one_place():
    assert _users(r"tomllib\.loads") == {"files.py"}
    # the artifact's own header is framing, not a user file
    assert _users(r"json\.loads") <= {"files.py", "export/artifact.py"}


def test_only_the_public_mjx_api_and_no_mujoco_in_the_controller():
    assert not _users(r"mjx\._src|mjx import _src")
    assert not {
        name for name in _users(r"import mujoco|from mujoco") if name.startswith("control/")
    }


def test_public_names_resolve_and_are_not_shadowed_by_submodules():
    import jaxwbc.export
    import jaxwbc.sim.loop  # importing a submodule must not rebind a public name
    from jaxwbc import sim

    for name in jaxwbc.__all__:
        assert getattr(jaxwbc, name) is not None
    for name in sim.__all__:
        assert getattr(sim, name) is not None
    assert callable(sim.rollout) and not isinstance(sim.rollout, type(jaxwbc))
    assert callable(jaxwbc.export.export)


# Each part of the package and its layer: a module imports only from its own part or from
# a lower layer. The root (`jaxwbc`) is the facade over the controller.
LAYERS = {
    "errors": 0,
    "files": 1, "tables": 1, "runtime": 1, "testing": 1,
    "control": 2,
    "jaxwbc": 3,
    "params_file": 4, "provenance": 4, "mcap_log": 4, "spec_file": 4,
    "sim": 5,
    "evaluate": 6, "export": 6,
    "sweep": 7,
    "deploy": 8,
    "selfcheck": 9,
    "cli": 10,
}  # fmt: skip


def _module_name(path: str) -> str:
    parts = ["jaxwbc", *path.removesuffix(".py").split("/")]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_graph() -> dict[str, set[str]]:
    """{module: the jaxwbc modules it imports}, function-level imports included (a
    `from package import submodule` counts as the submodule)."""
    modules = {_module_name(path): path for path in SOURCES}
    graph = {}
    for name, path in modules.items():
        package = name if path.endswith("__init__.py") else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(SOURCES[path])):
            if isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    above = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*above, *([node.module] if node.module else [])])
                targets |= {f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                            for a in node.names}  # fmt: skip
        graph[name] = {t for t in targets if t in modules and t != name}
    return graph


def _part(module: str) -> str:
    return module.split(".")[1] if "." in module else module


def test_imports_point_down_the_layers():
    graph = _import_graph()
    assert {_part(m) for m in graph} == set(LAYERS), "a new part needs its layer"
    upward = sorted(
        (module, target) for module, targets in graph.items() for target in targets
        if _part(module) != _part(target) and LAYERS[_part(target)] >= LAYERS[_part(module)]
    )  # fmt: skip
    assert not upward, upward


def test_no_module_imports_itself_through_others():
    graph = _import_graph()
    index, low, stack, on_stack, circles = {}, {}, [], set(), []

    def visit(module):  # Tarjan's strongly connected components
        index[module] = low[module] = len(index)
        stack.append(module)
        on_stack.add(module)
        for target in graph[module]:
            if target not in index:
                visit(target)
                low[module] = min(low[module], low[target])
            elif target in on_stack:
                low[module] = min(low[module], index[target])
        if low[module] == index[module]:
            component = []
            while not component or component[-1] != module:
                component.append(stack.pop())
                on_stack.discard(component[-1])
            if len(component) > 1:
                circles.append(sorted(component))

    for module in graph:
        if module not in index:
            visit(module)
    assert not circles, circles


# What a function may import for itself: optional extras and the modules that are heavy
# to import (MuJoCo and the MJCF built on it, matplotlib), so that `import jaxwbc` and a
# command's parser stay light. Everything else is imported once, at the top.
LAZY_IMPORTS = (
    "mujoco",
    "matplotlib",
    "ray",
    "cmaes",
    "optax",
    "scipy",
    "tqdm",
    "mcap",
    "rtde_control",
    "rtde_receive",
    "jaxwbc.sim.mjx_plant",
    "jaxwbc.sim.model",
)
# ... except in the commands' handlers, which import their machinery when they run, and
# the simulated robot's process, whose entry point sets up its runtime first
LAZY_ANYTHING = ("cli.py", "deploy/sim_process.py")


def test_imports_inside_functions_are_of_optional_or_heavy_modules():
    eager = []
    for path, text in SOURCES.items():
        if path.endswith("command.py") or path in LAZY_ANYTHING:
            continue
        for function in ast.walk(ast.parse(text)):
            if not isinstance(function, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            for node in ast.walk(function):
                if isinstance(node, ast.Import):
                    names = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and not node.level:
                    names = [f"{node.module}.{alias.name}" for alias in node.names]
                else:
                    continue
                eager += [(path, name) for name in names
                          if not any(name == lazy or name.startswith(f"{lazy}.")
                                     for lazy in LAZY_IMPORTS)]  # fmt: skip
    assert not eager, eager
