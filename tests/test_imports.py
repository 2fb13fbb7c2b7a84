"""The package's import graph: every module imports on its own, and no two modules import each other.

The graph is read statically with :mod:`ast`, function-level imports included (a deferred import
still ties the two modules together); imports under ``if TYPE_CHECKING:`` never run and are left
out. A package's ``__init__`` is a node like any module, but importing ``pkg.mod`` is not counted
as importing ``pkg``: that edge is Python's, not the code's.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import edar_rl

ROOT = Path(edar_rl.__file__).parent


def _module_name(path: Path) -> str:
    parts = ["edar_rl", *path.relative_to(ROOT).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imported(name: str, path: Path) -> set[str]:
    """The edar_rl modules ``name`` (at ``path``) imports, wherever in the file the import is."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def add(target: str) -> None:
        # the deepest edar_rl module that the dotted name starts with
        while target and target not in MODULES:
            target = target.rpartition(".")[0]
        if target and target != name:
            found.add(target)

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            for alias in node.names:
                # `from pkg import mod` imports the module pkg.mod, `from pkg import name` only pkg
                add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in MODULES else base)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(), filename=str(path)))
    return found


def import_graph() -> dict[str, set[str]]:
    """``{module: the edar_rl modules it imports}`` over the whole package."""
    return {name: _imported(name, path) for name, path in MODULES.items()}


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def strongconnect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return cycles


class TestImportGraph:
    def test_no_import_cycles(self):
        assert import_cycles(import_graph()) == []

    def test_finds_a_cycle(self):
        graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
        assert import_cycles(graph) == [["a", "b", "c"]]

    def test_counts_function_level_imports_not_type_checking_ones(self, tmp_path):
        path = tmp_path / "probe.py"
        path.write_text(
            "from typing import TYPE_CHECKING\n"
            "from edar_rl import keys as K\n"
            "if TYPE_CHECKING:\n"
            "    from edar_rl.modules import EDAR\n"
            "def f():\n"
            "    from edar_rl.data.format import EdarDataset\n"
        )
        assert _imported("edar_rl.probe", path) == {"edar_rl.keys", "edar_rl.data.format"}

    @pytest.mark.parametrize("name", sorted(n for n in MODULES if n != "edar_rl.pipeline"))
    def test_every_module_imports(self, name):
        importlib.import_module(name)


class TestDeprecatedPaths:
    def test_pipeline_still_exports_its_names_and_warns(self):
        sys.modules.pop("edar_rl.pipeline", None)
        with pytest.warns(DeprecationWarning, match=r"edar_rl\.pipeline is deprecated.*edar_rl\.agent"):
            pipeline = importlib.import_module("edar_rl.pipeline")
        from edar_rl.agent import Agent
        from edar_rl.context import ContextSpec
        from edar_rl.data.training_batches import make_chunk_dataset
        from edar_rl.policies.instruction import make_instruction_encoder

        assert pipeline.Agent is Agent and pipeline.ContextSpec is ContextSpec
        assert pipeline.make_chunk_dataset is make_chunk_dataset
        assert pipeline.make_instruction_encoder is make_instruction_encoder
        assert set(pipeline.__all__) <= set(vars(pipeline))

    def test_new_paths_do_not_warn(self):
        # a fresh interpreter: re-importing the modules here would make second copies of their classes
        # (one interpreter for both halves: each start imports torch and TorchRL)
        code = ("import edar_rl.agent, edar_rl.context, edar_rl.data.training_batches, edar_rl.training_state\n"
                "print('new paths imported')\n"
                "import edar_rl.pipeline")
        # only this deprecation is an error: a dependency's own warnings are not what is tested
        strict = [sys.executable, "-W", "error:edar_rl.pipeline is deprecated:DeprecationWarning", "-c"]
        run = subprocess.run([*strict, code], capture_output=True, text=True)
        assert run.stdout.strip() == "new paths imported", run.stderr  # the new paths raised no deprecation
        assert run.returncode != 0 and "DeprecationWarning: edar_rl.pipeline is deprecated" in run.stderr
