"""Lint and types: ruff (rules and format) and mypy, with the configuration of pyproject.toml.

Each tool runs as a subprocess on the source tree, so that CI (``.ci/run``, the README's
test command) checks what a developer runs by hand (docs/development.md, "Lint and types");
a failure shows the tool's own report. A suppression comment (``# noqa``, ``# type:
ignore``) must say on its line why the rule does not apply: ``# noqa: B027 - optional hook``,
``# type: ignore[misc]  # set by the first solve`` (mypy takes a reason as a second comment).
"""

from __future__ import annotations

import io
import re
import subprocess
import sys
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: what ruff checks; mypy checks the ``files`` of ``[tool.mypy]``
TREES = ("daemon", "drivers", "plant_fmu", "bench", "tests")

# a suppression, its codes, then what follows on the line: that must hold a reason
_NOQA = re.compile(r"#\s*noqa(?::\s*[A-Z]+[0-9]+(?:\s*,\s*[A-Z]+[0-9]+)*)?(?P<rest>.*)$")
_IGNORE = re.compile(r"#\s*type:\s*ignore(?:\[[^\]]*\])?(?P<rest>.*)$")


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, check=False
    )


def _report(proc: subprocess.CompletedProcess[str]) -> str:
    return f"exit {proc.returncode}\n{proc.stdout}{proc.stderr}"


def test_ruff_check_is_clean() -> None:
    proc = _run("ruff", "check", "--no-fix", *TREES)
    assert proc.returncode == 0, _report(proc)


def test_ruff_format_leaves_every_file_unchanged() -> None:
    proc = _run("ruff", "format", "--check", "--diff", *TREES)
    assert proc.returncode == 0, _report(proc)


@pytest.mark.slow
def test_mypy_is_clean() -> None:
    proc = _run("mypy")
    assert proc.returncode == 0, _report(proc)


def _suppressions(source: str) -> list[tuple[int, str, str]]:
    """``(line, comment, reason)`` of every suppression comment (comments only, not strings)."""
    found = []
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type != tokenize.COMMENT:
            continue
        for pattern in (_NOQA, _IGNORE):
            m = pattern.search(tok.string)
            if m:
                found.append((tok.start[0], tok.string, m["rest"].strip(" #-:;,()")))
    return found


def test_the_suppression_scanner_tells_a_reason_from_none() -> None:
    src = (
        "a = 1  # noqa: E731\n"
        "b = 2  # noqa: B027 - optional hook\n"
        "c = 3  # type: ignore[misc]\n"
        "d = 4  # type: ignore[arg-type]  # numpy's stubs take no tuple here\n"
        "e = '# noqa'\n"
    )
    assert [(n, reason) for n, _, reason in _suppressions(src)] == [
        (1, ""),
        (2, "optional hook"),
        (3, ""),
        (4, "numpy's stubs take no tuple here"),
    ]


def _unexplained() -> list[str]:
    out = []
    for tree in TREES:
        for path in sorted((ROOT / tree).rglob("*.py")):
            for line, comment, reason in _suppressions(path.read_text(encoding="utf-8")):
                if not reason:
                    out.append(f"{path.relative_to(ROOT)}:{line}: {comment}")
    return out


@pytest.mark.parametrize("kind", ["noqa", "type: ignore"])
def test_every_suppression_states_its_reason_on_its_line(kind: str) -> None:
    missing = [s for s in _unexplained() if kind in s]
    assert not missing, f"{kind} without a reason on the line:\n" + "\n".join(missing)
