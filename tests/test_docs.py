"""The documentation site builds without a warning, lists every configuration key and cites
only files that exist.

The build runs Sphinx as ``python -m sphinx -W`` in a child process on a temporary output
folder, as a developer builds it by hand (``pip install -e '.[docs]'``). The key list comes
from ``tankd config`` itself (its printed example files), not from the generator that writes
the reference page, so a key the generator missed fails here.
"""

from __future__ import annotations

import html
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

# one worker runs this module: its fixtures (the site)
# are made once, not on each worker
pytestmark = pytest.mark.xdist_group("docs")

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"

#: a table header of the example files, commented out or not: ``[loop]``, ``# [[a.b]]``
_TABLE = re.compile(r"^(?:# )?\[\[?(?P<name>[A-Za-z0-9_.]+)\]\]?(?:\s|$)")
#: a key line of the example files, commented out or not: ``period = 0.01``, ``# at_s = 150.0``
_KEY = re.compile(r"^(?:# )?(?P<key>[A-Za-z_][A-Za-z0-9_]*) = ")
#: a repository path the docs cite in a code span
_CITED = re.compile(r"`((?:daemon|drivers|plant_fmu|bench|deploy|tests|docs|\.ci)/[\w./-]*\w)`")
#: a repository path the code cites (comments, docstrings, messages)
_PATH = re.compile(r"\b(?:daemon|drivers|plant_fmu|bench|deploy|tests|docs|\.ci)/[\w./-]*\w")
#: paths that are made at run time, and placeholders (``bench/NAME.py``)
_MADE = re.compile(r"^plant_fmu/out\b|/[A-Z]+\.\w+$")
#: design notes outside the repository, which the code must not cite
_OUTSIDE = re.compile(r"\b(PLANT|BOARD_PROTOCOL|OFFSET_FREE|ARCHITECTURE)\.md\b")


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The HTML site, built once for this module's tests (warnings are errors)."""
    _need_sphinx()
    out = tmp_path_factory.mktemp("site")
    proc = _build(DOCS, out)
    assert proc.returncode == 0, f"sphinx-build failed:\n{proc.stdout}{proc.stderr}"
    return out


def _need_sphinx() -> None:
    """Skip, naming the extra, where the documentation tools are not installed."""
    pytest.importorskip("sphinx", reason="the docs need Sphinx: pip install -e '.[docs]'")
    pytest.importorskip("myst_parser", reason="the docs need myst-parser: pip install -e '.[docs]'")


def _build(src: Path, out: Path) -> subprocess.CompletedProcess[str]:
    """``sphinx-build -W`` of ``src`` into ``out`` in a child process."""
    return subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html",
         "-d", str(out / ".doctrees"), str(src), str(out)],
        cwd=ROOT, capture_output=True, text=True, check=False,
    )  # fmt: skip


def _text(page: Path) -> str:
    """A built page's text: tags removed, entities decoded."""
    return html.unescape(re.sub(r"<[^>]+>", "", page.read_text()))


def _printed_keys(*args: str) -> list[str]:
    """Every ``table.key`` of the example file that ``tankd config ARGS`` prints."""
    out = subprocess.run(
        [sys.executable, "-m", "daemon", "config", *args],
        cwd=ROOT, capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    keys, table = [], ""
    for line in out.splitlines():
        if m := _TABLE.match(line):
            table = m.group("name")
        elif (m := _KEY.match(line)) and table:
            keys.append(f"{table}.{m.group('key')}")
    return keys


@pytest.mark.slow
def test_site_builds_without_warnings(site: Path) -> None:
    for page in ("index", "configuration", "concepts", "operations", "protocol", "api"):
        assert (site / f"{page}.html").is_file(), page
    api = _text(site / "api.html")
    for name in ("Controller", "Command", "Estimate", "Driver", "Reading", "Status", "PlantFault"):
        assert name in api, f"{name} is not in the API reference"


@pytest.mark.slow
def test_reference_lists_every_key_tankd_config_prints(site: Path) -> None:
    keys = _printed_keys() + _printed_keys("--emulator")
    # the parser itself must see the file: a few keys every version has
    assert {"loop.period", "service.plant", "plant.kq", "emulator.period"} <= set(keys)
    assert len(keys) > 100
    text = _text(site / "configuration.html")
    missing = [k for k in keys if k not in text]
    assert not missing, f"keys `tankd config` prints but the reference lacks: {missing}"


@pytest.mark.slow
def test_pages_added_later_are_in_the_contents(tmp_path: Path) -> None:
    """Other pages and benchmark pages appear through the index's globs, without an edit of it
    (a page in no table of contents would be a warning, so an error here)."""
    _need_sphinx()
    src = tmp_path / "docs"
    shutil.copytree(DOCS, src, ignore=shutil.ignore_patterns("_build"))
    added = ["plugins", "operations-limits", "plant-fidelity", "benchmarks/a-new-topic"]
    for name in added:
        (src / f"{name}.md").write_text(f"# Added {name}\n\nA page written later.\n")
    proc = _build(src, tmp_path / "out")
    assert proc.returncode == 0, f"sphinx-build failed:\n{proc.stdout}{proc.stderr}"
    index = (tmp_path / "out" / "index.html").read_text()
    for name in added:
        assert f'href="{name}.html"' in index, f"{name} is not in the contents"


def _current(page: Path) -> str:
    """The page's text; of the CHANGELOG, the unreleased part only: a released entry names
    the files as they were on its date."""
    text = page.read_text()
    return text.split("\n## 2", 1)[0] if page.name == "CHANGELOG.md" else text


def test_every_path_the_docs_cite_exists() -> None:
    pages = [ROOT / "README.md", ROOT / "CHANGELOG.md", *DOCS.rglob("*.md")]
    cited = {
        (page.relative_to(ROOT), path)
        for page in pages
        if "_build" not in page.parts
        for path in _CITED.findall(_current(page))
    }
    assert cited, "no citation found: the pattern no longer matches the pages"
    missing = sorted((str(p), c) for p, c in cited if not (ROOT / c.rstrip("/")).exists())
    assert not missing, f"cited paths that do not exist (page, path): {missing}"


def test_every_path_the_code_cites_exists() -> None:
    trees = ("daemon", "drivers", "plant_fmu", "bench", "deploy", "tests", ".ci")
    sources = [
        p
        for tree in trees
        for p in (ROOT / tree).rglob("*")
        if p.is_file() and p.suffix in {".py", ".c", ".h", ".xml", ".toml", ".service", ""}
    ]
    outside, missing = [], []
    for src in sources:
        text = src.read_text(errors="replace")
        where = str(src.relative_to(ROOT))
        outside += [f"{where}: {m.group(0)}" for m in _OUTSIDE.finditer(text)]
        missing += [
            f"{where}: {m}"
            for m in _PATH.findall(text)
            if not _MADE.search(m) and not (ROOT / m).exists()
        ]
    assert not outside, f"citations of notes that are not in the repository: {outside}"
    assert not missing, f"cited paths that do not exist: {missing}"
