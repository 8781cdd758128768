"""Static checks of the package: ruff and mypy clean (rules and settings from pyproject.toml), and an import
graph without cycles.

ruff and mypy come with the ``test`` extra; without them these tests skip locally and fail under ``CI=true``
(``conftest.missing``). The import graph is read with ``ast`` from the sources (nothing is imported).
"""
from __future__ import annotations

import ast
import importlib.metadata
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO, missing

PKG = "profusion_live"


#: The stub packages of the ``test`` extra that mypy reads (without one, mypy reports the module as untyped).
MYPY_STUBS = ("types-PyYAML", "types-tqdm", "scipy-stubs")


def _tool(name: str, *args: str, needs: tuple[str, ...] = (), timeout: float = 900) -> subprocess.CompletedProcess[str]:
    """Run ``python -m <name> args`` from the repository root with this interpreter (skip, or fail with
    ``CI=true``, when it or one of the distributions ``needs`` is not installed)."""
    absent = [name] if importlib.util.find_spec(name) is None else []
    for dist in needs:
        try:
            importlib.metadata.distribution(dist)
        except importlib.metadata.PackageNotFoundError:
            absent.append(dist)
    if absent:
        missing(f"{', '.join(absent)} not installed (pip install -e '.[test]')")
    return subprocess.run([sys.executable, "-m", name, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, check=False)


def test_ruff_clean() -> None:
    r = _tool("ruff", "check", "--output-format", "concise", PKG)
    assert r.returncode == 0, f"ruff check {PKG} is not clean:\n{r.stdout}{r.stderr}"


def test_mypy_clean() -> None:
    # The settings (python_version, per-module ignore_missing_imports, packages) are [tool.mypy] in pyproject.
    r = _tool("mypy", needs=MYPY_STUBS)
    assert r.returncode == 0, f"mypy {PKG} is not clean:\n{r.stdout}{r.stderr}"


# --- import graph ----------------------------------------------------------------------------------------

def _modules() -> dict[str, Path]:
    """Dotted name -> source file of every module of the package (``pkg/__init__.py`` is ``pkg``)."""
    out: dict[str, Path] = {}
    for p in sorted((REPO / PKG).rglob("*.py")):
        parts = list(p.relative_to(REPO).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = p
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.Module, deferred: bool) -> list[ast.Import | ast.ImportFrom]:
    """The import statements run when the module is imported (``deferred=False``: module level, including
    inside module-level ``if``/``try``/``with``, excluding ``if TYPE_CHECKING:``), or those run later, inside
    functions and methods (``deferred=True``)."""
    found: list[ast.Import | ast.ImportFrom] = []

    def walk(body: list[ast.stmt], in_def: bool) -> None:
        for node in body:
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                if in_def == deferred:
                    found.append(node)
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                walk(node.body, True)
            elif isinstance(node, ast.ClassDef):
                walk(node.body, in_def)
            elif isinstance(node, ast.If):
                if not _is_type_checking(node.test):
                    walk(node.body, in_def)
                walk(node.orelse, in_def)
            elif isinstance(node, ast.Try):
                for b in (node.body, node.orelse, node.finalbody, *[h.body for h in node.handlers]):
                    walk(b, in_def)
            elif isinstance(node, (ast.With, ast.For, ast.While)):
                walk(node.body, in_def)
                walk(getattr(node, "orelse", []), in_def)

    walk(tree.body, False)
    return found


def import_graph(deferred: bool = False) -> dict[str, set[str]]:
    """Module -> the package's modules it imports (module-level imports, or with ``deferred`` the imports
    inside functions). ``from a import b`` points at ``a.b`` when that is a module, else at ``a``."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        is_pkg = path.name == "__init__.py"
        for node in _imports(ast.parse(path.read_text(), str(path)), deferred):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                if node.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[:len(base) - (node.level - 1)]
                    src = ".".join(base + ([node.module] if node.module else []))
                else:
                    src = node.module or ""
                targets = [f"{src}.{a.name}" if f"{src}.{a.name}" in mods else src for a in node.names]
            for t in targets:
                # `import a.b.c` names a.b.c; point at the deepest name that is one of our modules.
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                if t and t != mod:
                    graph[mod].add(t)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as ``[a, b, ..., a]``, or None (iterative DFS, deterministic order)."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    for root in sorted(graph):
        if state.get(root):
            continue
        stack: list[tuple[str, list[str]]] = [(root, sorted(graph[root]))]
        path = [root]
        state[root] = 1
        while stack:
            node, todo = stack[-1]
            if not todo:
                stack.pop()
                path.pop()
                state[node] = 2
                continue
            nxt = todo.pop(0)
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append((nxt, sorted(graph.get(nxt, ()))))
    return None


def all_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Cycles of ``graph`` until none is left, each found after cutting the closing edge of the one before
    (every strongly connected tangle shows up at least once)."""
    g = {k: set(v) for k, v in graph.items()}
    out = []
    while (c := find_cycle(g)) is not None:
        out.append(c)
        g[c[-2]].discard(c[-1])
    return out


def _say(cycles: list[list[str]]) -> str:
    return "\n".join(" -> ".join(m.removeprefix(PKG + ".") for m in c) for c in cycles)


def test_import_graph_reads_the_package() -> None:
    # The graph must see the package's real edges, or the cycle test below could pass on an empty graph.
    g = import_graph()
    assert len(g) > 50
    assert "profusion_live.frame" in g["profusion_live.datasets.base"]
    assert "profusion_live.errors" in g["profusion_live"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    assert len(all_cycles({"a": {"b"}, "b": {"a", "c"}, "c": {"c2"}, "c2": {"c"}})) == 2


def test_no_import_cycles_at_module_level() -> None:
    cycles = all_cycles(import_graph())
    assert not cycles, f"module-level import cycles:\n{_say(cycles)}"


def test_no_import_cycles_counting_deferred_imports() -> None:
    """Imports inside functions (heavy libraries imported lazily) must not be a way around a cycle either:
    two modules that need each other are one idea in two homes."""
    g = import_graph()
    for mod, deps in import_graph(deferred=True).items():
        g[mod] |= deps
    cycles = all_cycles(g)
    assert not cycles, f"import cycles (counting the imports inside functions):\n{_say(cycles)}"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
