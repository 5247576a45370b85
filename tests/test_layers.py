"""The package's layers: each module imports only from its own layer or the layers below, and no
import circle exists, function-level imports included (an import hidden in a function is still
an edge). Imports under ``if TYPE_CHECKING:`` are for annotations only and are not counted there;
inside one subpackage they are: two modules of a subpackage that each need the other's names,
if only for annotations, are one idea split in two or a piece to move down."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "safectrl"

LAYERS = ["base", "tasks", "envs", "critic", "control", "rl", "store", "experiments", "report", "bench", "cli"]
"""Bottom to top. ``base`` is the top-level modules (errors, io, paths, progress, machine)."""


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def layer_of(module: str) -> str:
    parts = module.split(".")
    if parts[1:] == ["__main__"]:  # ``python -m safectrl``: the command line's entry point, on top
        return "cli"
    if len(parts) >= 2 and parts[1] in LAYERS:
        return parts[1]
    return "base"


def _type_checking_lines(tree: ast.AST) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", None)) == "TYPE_CHECKING":
            for sub in node.body:
                for n in ast.walk(sub):
                    if hasattr(n, "lineno"):
                        lines.add(n.lineno)
    return lines


def _function_lines(tree: ast.AST) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            lines |= {n.lineno for n in ast.walk(node) if hasattr(n, "lineno") and n is not node}
    return lines


def imports_of(path: Path, modules: set[str], me: str | None = None, *, annotations: bool = False,
               deferred: bool = True) -> set[str]:
    """The safectrl modules ``path`` imports (resolved to a module file where the name is one);
    with ``annotations``, those imported under ``if TYPE_CHECKING:`` too; without ``deferred``,
    not those imported inside a function (a look-up made when the function runs)."""
    tree = ast.parse(path.read_text(), str(path))
    skip = set() if annotations else _type_checking_lines(tree)
    if not deferred:
        skip |= _function_lines(tree)
    out: set[str] = set()
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("safectrl")}
        elif (isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("safectrl")
              and node.level == 0):
            for alias in node.names:
                candidate = f"{node.module}.{alias.name}"
                out.add(candidate if candidate in modules else node.module)
    me = me or module_name(path)
    return {m for m in out if m in modules and m != me}


def graph(*, annotations: bool = False, deferred: bool = True) -> dict[str, set[str]]:
    files = {module_name(p): p for p in PACKAGE.rglob("*.py") if "_data" not in p.parts}
    return {name: imports_of(path, set(files), annotations=annotations, deferred=deferred)
            for name, path in files.items()}


def circles(edges: dict[str, set[str]]) -> list[str]:
    """Every circle a depth-first walk of ``edges`` closes, as ``a -> b -> a``."""
    state: dict[str, int] = {}
    stack: list[str] = []
    found: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for dep in sorted(edges.get(node, ())):
            if state.get(dep) == 1:
                found.append(" -> ".join(stack[stack.index(dep):] + [dep]))
            elif dep not in state:
                visit(dep)
        stack.pop()
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node)
    return found


def _canonical(circle: str) -> str:
    """A circle written from its first module in sorted order (the same whichever the walk met first)."""
    nodes = circle.split(" -> ")[:-1]
    k = nodes.index(min(nodes))
    return " -> ".join(nodes[k:] + nodes[:k] + [nodes[k]])


def test_every_module_belongs_to_a_known_layer() -> None:
    for name in graph():
        parts = name.split(".")
        if len(parts) > 2:
            assert parts[1] in LAYERS, f"{name} is in a folder that is not a layer ({', '.join(LAYERS)})"


def test_no_module_imports_from_a_layer_above_its_own() -> None:
    g = graph()
    upward = [f"{a} ({layer_of(a)}) imports {b} ({layer_of(b)})" for a, deps in g.items() for b in deps
              if LAYERS.index(layer_of(b)) > LAYERS.index(layer_of(a)) and a != "safectrl"]
    assert not upward, "upward imports:\n" + "\n".join(sorted(upward))


def test_no_import_circle() -> None:
    # the package's own __init__ imports the errors for its public names only
    found = circles(graph())
    assert not found, "import circles:\n" + "\n".join(found)


@pytest.mark.parametrize("subpackage", LAYERS[1:])
def test_no_import_circle_inside_a_subpackage(subpackage: str) -> None:
    """Among one subpackage's modules (its ``__init__`` and nested packages included), no circle
    in what their definitions need: module-level imports and annotation-only ones. An import
    inside a function is a look-up when it runs (a RunSpec looking its method up in the
    catalogue, whose method modules name RunSpec in their annotations); the whole-package test
    above counts it."""
    prefix = f"safectrl.{subpackage}"
    inside = {m: deps for m, deps in graph(annotations=True, deferred=False).items()
              if m == prefix or m.startswith(prefix + ".")}
    found = {_canonical(c) for c in circles({m: {d for d in deps if d in inside} for m, deps in inside.items()})}
    assert not found, f"import circles inside {prefix}:\n" + "\n".join(sorted(found))


def _circle_detected(edges: dict[str, set[str]]) -> bool:
    seen: dict[str, int] = {}

    def visit(n: str) -> bool:
        seen[n] = 1
        for d in edges.get(n, ()):
            if seen.get(d) == 1 or (d not in seen and visit(d)):
                return True
        seen[n] = 2
        return False

    return any(visit(n) for n in list(edges) if n not in seen)


def test_the_walker_sees_function_level_imports(tmp_path: Path) -> None:
    """The check itself can fail: a function-level import is an edge, TYPE_CHECKING is not."""
    src = tmp_path / "m.py"
    src.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from safectrl.cli.main import main\n"
                   "def f():\n    from safectrl.experiments.spec import Budget\n")
    modules = {"safectrl.experiments.spec", "safectrl.cli.main"}
    found = imports_of(src, modules, me="safectrl.m")
    assert found == {"safectrl.experiments.spec"}
    assert imports_of(src, modules, me="safectrl.m", annotations=True) == modules, "inside a subpackage: counted"
    assert _circle_detected({"a": {"b"}, "b": {"a"}}) and not _circle_detected({"a": {"b"}, "b": set()})
    assert [_canonical(c) for c in circles({"b": {"a"}, "a": {"c"}, "c": {"b"}})] == ["a -> c -> b -> a"]


@pytest.mark.parametrize("layer", LAYERS[1:])
def test_each_layer_is_a_package(layer: str) -> None:
    assert (PACKAGE / layer / "__init__.py").is_file()


def test_the_run_spec_and_the_store_import_without_the_catalogue() -> None:
    """A method module may name RunSpec: importing it (or the result store) imports neither the
    catalogue nor the method modules nor torch; the spec looks its method up when it is made."""
    import subprocess
    import sys

    code = ("import sys, safectrl.experiments.spec, safectrl.store.results\n"
            "bad = [m for m in ('safectrl.experiments.catalogue', 'safectrl.experiments.methods', 'torch') "
            "if m in sys.modules]\n"
            "assert not bad, bad\n"
            "from safectrl.experiments import RunSpec\n"
            "assert RunSpec('circumnavigation', 'cbf', 0).settings.alpha > 0\n"
            "assert 'safectrl.experiments.catalogue' in sys.modules\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
