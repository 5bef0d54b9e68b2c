"""The layout is the architecture: the import contracts of pyproject.toml hold, no module is
part of an import cycle, and the top of ``daemon/`` stays small.

Two readings of the same imports, side by side: import-linter's (the contracts, on its own
import graph) and this file's own walk of every ``import`` statement in the tree's syntax,
inside functions and under ``TYPE_CHECKING`` included, for the cycles.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("daemon", "drivers", "plant_fmu")


def _modules(root: Path) -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (root / pkg).rglob("*.py"):
            parts = path.relative_to(root).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = path
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path]) -> Iterator[str]:
    """The tree's modules that ``name`` imports, wherever the statement is."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            # `from pkg import mod` imports the module pkg.mod; `from mod import name`, mod
            targets = [
                f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names
            ]
        else:
            continue
        yield from (t for t in targets if t in mods and t != name)


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    mods = _modules(root)
    return {name: set(_imports(name, path, mods)) for name, path in mods.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                component = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    component.append(w)
                    if w == v:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_the_cycle_finder_finds_a_planted_cycle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_is_part_of_an_import_cycle() -> None:
    found = cycles(import_graph())
    assert not found, "import cycles (counting imports in functions and under TYPE_CHECKING):\n" + (
        "\n".join(" <-> ".join(c) for c in found)
    )


def test_the_top_of_daemon_keeps_at_most_eight_modules() -> None:
    top = sorted(p.name for p in (ROOT / "daemon").glob("*.py"))
    assert len(top) <= 8, top


def _lint_imports(root: Path) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("lint-imports")
    if not exe.exists():
        pytest.skip("import-linter is not installed: pip install -e '.[test]'")
    env = {**os.environ, "PYTHONPATH": str(root), "NO_COLOR": "1"}
    return subprocess.run(
        [str(exe), "--config", str(root / "pyproject.toml"), "--no-cache"],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
    )


@pytest.mark.xdist_group("lint-imports")
def test_the_import_contracts_of_pyproject_are_kept() -> None:
    proc = _lint_imports(ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "0 broken" in proc.stdout


@pytest.mark.xdist_group("lint-imports")
def test_a_driver_that_imports_the_service_breaks_the_contracts(tmp_path: Path) -> None:
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    base = tmp_path / "drivers" / "base.py"
    base.write_text(base.read_text() + "\nfrom daemon.service import settings  # noqa\n")
    proc = _lint_imports(tmp_path)
    assert proc.returncode != 0, proc.stdout
    assert "drivers.base -> daemon.service.settings" in proc.stdout


def _sizes(root: Path = ROOT) -> tuple[list[str], list[str]]:
    """Modules over 500 lines, outside the compiled ``*_jit.py`` kernels, and functions over 50,
    everywhere (a kernel's module keeps its compiled helpers together; its functions are
    inlined steps of the algorithm).
    """
    long_modules, long_functions = [], []
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            text = path.read_text()
            rel = path.relative_to(root)
            if len(text.splitlines()) > 500 and not path.name.endswith("_jit.py"):
                long_modules.append(f"{rel}: {len(text.splitlines())} lines")
            for node in ast.walk(ast.parse(text)):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    n = (node.end_lineno or node.lineno) - node.lineno + 1
                    if n > 50:
                        long_functions.append(f"{rel}:{node.lineno} {node.name}: {n} lines")
    return long_modules, long_functions


def test_modules_and_functions_keep_to_their_sizes() -> None:
    long_modules, long_functions = _sizes()
    assert not long_modules, f"modules over 500 lines: {long_modules}"
    assert not long_functions, f"functions over 50 lines: {long_functions}"


def test_the_size_check_sees_a_long_function(tmp_path: Path) -> None:
    (tmp_path / "daemon").mkdir()
    body = "".join(f"    x{i} = {i}\n" for i in range(50))
    (tmp_path / "daemon" / "long.py").write_text(f"def f():\n{body}")
    for pkg in PACKAGES[1:]:
        (tmp_path / pkg).mkdir()
    assert _sizes(tmp_path) == ([], [f"{Path('daemon', 'long.py')}:1 f: 51 lines"])


def test_the_size_check_sees_a_long_kernel_but_not_a_long_kernel_module(tmp_path: Path) -> None:
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
    body = "".join(f"    x{i} = {i}\n" for i in range(50))
    (tmp_path / "daemon" / "_k_jit.py").write_text(f"def f():\n{body}" + "\n" * 500)
    (tmp_path / "daemon" / "big.py").write_text("\n" * 501)
    assert _sizes(tmp_path) == (
        [f"{Path('daemon', 'big.py')}: 501 lines"],
        [f"{Path('daemon', '_k_jit.py')}:1 f: 51 lines"],
    )
