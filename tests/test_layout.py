"""Tier 4, wiring: the package's layout is its data flow (docs/architecture.md).

Every import between ``poro_nerfstudio``'s modules, function-level ones included (an ``if TYPE_CHECKING:`` block is
not run, so it is not an import), goes from a stage to a stage below it, and the modules' import graph has no cycle.
The checks read the sources with ``ast``, so they see imports that no test executes.
"""

from __future__ import annotations

import ast
import pathlib
from typing import Dict, Iterator, List, Set, Tuple

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "poro_nerfstudio"

STAGE_RANK = {"fields": 0, "rendering": 0, "data": 0, "sampling": 1, "engine": 1, "viewer": 2, "models": 3,
              "export": 4, "method_configs": 5, "": 6}  # fmt: skip
"""The stages, lowest first: a module may import its own stage and stages of a lower rank, never one of the same
rank (``fields`` does not import ``rendering``) or above. ``""`` is the package's ``__init__`` (the public API)."""


def module_files() -> Dict[str, pathlib.Path]:
    """Dotted module name -> source file, ``method_configs/`` installed as ``poro_nerfstudio.method_configs``."""
    files = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    for path in (ROOT / "method_configs").glob("*.py"):
        stem = "" if path.stem == "__init__" else "." + path.stem
        files["poro_nerfstudio.method_configs" + stem] = path
    return files


def _type_checking_block(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def _imports(tree: ast.AST) -> Iterator[Tuple[str, List[str]]]:
    """(module, imported names) for each import statement, at any depth, outside ``if TYPE_CHECKING:`` blocks."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if _type_checking_block(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, []
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module, [alias.name for alias in node.names]
        stack.extend(ast.iter_child_nodes(node))


def import_graph(files: Dict[str, pathlib.Path]) -> Dict[str, Set[str]]:
    """Module -> the package modules it imports (``from pkg import mod`` counts as importing ``pkg.mod``)."""
    graph: Dict[str, Set[str]] = {}
    for name, path in files.items():
        edges = set()
        for module, names in _imports(ast.parse(path.read_text())):
            if not module.startswith("poro_nerfstudio"):
                continue
            targets = [f"{module}.{n}" for n in names if f"{module}.{n}" in files] or [module]
            edges.update(t for t in targets if t in files and t != name)
        graph[name] = edges
    return graph


def stage_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def layering_violations(graph: Dict[str, Set[str]]) -> List[str]:
    """Each import from a stage to another of the same or a higher rank."""
    bad = []
    for source, targets in graph.items():
        for target in targets:
            a, b = stage_of(source), stage_of(target)
            if a != b and not STAGE_RANK[b] < STAGE_RANK[a]:
                bad.append(f"{source} ({a or 'package'}) imports {target} ({b or 'package'})")
    return sorted(bad)


def find_cycle(graph: Dict[str, Set[str]]) -> List[str]:
    """One import cycle as a list of modules (first == last), or [] when there is none (depth-first search)."""
    state: Dict[str, int] = {}  # 1: on the current path, 2: done
    path: List[str] = []

    def visit(node: str) -> List[str]:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        path.pop()
        state[node] = 2
        return []

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return []


@pytest.fixture(scope="module")
def graph() -> Dict[str, Set[str]]:
    return import_graph(module_files())


def test_every_module_is_in_a_known_stage():
    unknown = sorted(m for m in module_files() if stage_of(m) not in STAGE_RANK)
    assert not unknown, f"modules outside the stages of STAGE_RANK (add the stage, with its rank): {unknown}"


def test_a_stage_imports_only_stages_below_it(graph):
    assert not layering_violations(graph)


def test_the_package_has_no_import_cycle(graph):
    assert not find_cycle(graph)


def test_the_checks_find_a_cycle_and_an_upward_import():
    """The checkers themselves, on a graph with a lazy upward import (a field importing a model) and a cycle."""
    graph = {
        "poro_nerfstudio.fields.a": {"poro_nerfstudio.models.b"},
        "poro_nerfstudio.models.b": {"poro_nerfstudio.fields.a"},
        "poro_nerfstudio.rendering.c": {"poro_nerfstudio.fields.a"},  # same rank, another stage
    }
    assert find_cycle(graph)[0] == find_cycle(graph)[-1]
    assert len(layering_violations(graph)) == 2
    source = "def f():\n    from poro_nerfstudio.models import b\nif TYPE_CHECKING:\n    import poro_nerfstudio.x\n"
    assert [m for m, _ in _imports(ast.parse(source))] == ["poro_nerfstudio.models"]


def test_the_package_is_a_few_top_level_modules_over_stage_subpackages():
    top_modules = [p for p in PACKAGE.glob("*.py")]
    subpackages = [p for p in PACKAGE.iterdir() if (p / "__init__.py").exists()]
    assert len(top_modules) <= 8, top_modules
    assert len(subpackages) >= 4, subpackages
    long = {str(p.relative_to(ROOT)): n for p in PACKAGE.rglob("*.py") if (n := len(p.read_text().splitlines())) > 400}
    assert not long, f"modules over 400 lines (split them along the data flow): {long}"


def test_the_training_forward_does_not_know_the_viewer(graph):
    """Only the viewer reads which frame nerfstudio's viewer is rendering (a thread's state): no module outside
    ``viewer/`` imports ``viewer.render_thread``, and no module outside it keeps thread-local state."""
    readers = sorted(m for m, targets in graph.items()
                     if "poro_nerfstudio.viewer.render_thread" in targets and stage_of(m) != "viewer")
    assert not readers
    local_state = sorted(m for m, p in module_files().items()
                         if stage_of(m) != "viewer" and "threading.local" in p.read_text())
    assert not local_state


def test_the_public_api_resolves():
    import poro_nerfstudio

    assert poro_nerfstudio.__all__
    missing = [name for name in poro_nerfstudio.__all__ if getattr(poro_nerfstudio, name, None) is None]
    assert not missing
    with pytest.raises(AttributeError):
        poro_nerfstudio.not_a_name  # noqa: B018
