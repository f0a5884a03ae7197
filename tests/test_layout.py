"""The package's layout rules (issue "One home for each concept"): no import circles, no file over 600 lines,
``envs/`` generic, every tier a package of :mod:`rfd_torchrl.tasks`.

The import graph is read statically from each module's top-level imports (imports inside functions are
lazy by design and do not count), so a circle is found even when import order happens to hide it.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "rfd_torchrl"


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in PKG.rglob("*.py")}


def _top_level_imports(path: Path) -> set[str]:
    """The library modules ``path`` imports at module level (``from a.b import c`` -> ``a.b.c`` when that is a module)."""
    tree = ast.parse(path.read_text())
    found: set[str] = set()
    for node in tree.body:  # module level only; also inside top-level try/if blocks
        stack = [node]
        while stack:
            n = stack.pop()
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                continue
            if isinstance(n, ast.Import):
                found |= {a.name for a in n.names if a.name in MODULES}
            elif isinstance(n, ast.ImportFrom) and n.module and n.level == 0 and n.module.startswith("rfd_torchrl"):
                for a in n.names:
                    sub = f"{n.module}.{a.name}"
                    found.add(sub if sub in MODULES else n.module)
            elif isinstance(n, (ast.If, ast.Try)):
                stack.extend(ast.iter_child_nodes(n))
    return {m for m in found if m in MODULES}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_finds_a_planted_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    graph = {m: _top_level_imports(p) - {m} for m, p in MODULES.items()}
    assert _cycles(graph) == []


@pytest.mark.parametrize("path", sorted(PKG.rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_file_over_600_lines(path):
    assert len(path.read_text().splitlines()) <= 600


def test_envs_are_generic():
    """``rfd_torchrl/envs`` names no tier outside docstring examples (``>>>`` lines)."""
    tier = re.compile(r"robosuite|libero|embedded", re.IGNORECASE)
    hits = []
    for path in sorted((PKG / "envs").rglob("*.py")):
        for no, line in enumerate(path.read_text().splitlines(), 1):
            code = line.strip()
            if tier.search(code) and not code.startswith((">>>", "...")):
                hits.append(f"{path.relative_to(ROOT)}:{no}: {code}")
    assert hits == []


def test_every_tier_is_a_task_package():
    for tier in ("embedded", "robomimic", "libero"):
        package = PKG / "tasks" / tier
        assert (package / "__init__.py").is_file() and (package / "task.py").is_file(), tier
