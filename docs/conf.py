"""Sphinx configuration of the tankd documentation (MyST Markdown pages, autodoc for the API).

Build: ``python -m sphinx -W -b html docs docs/_build/html`` (``pip install -e '.[docs]'``).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE / "_ext"), str(HERE.parent)]

import daemon  # noqa: E402 - after the path set-up above

project = "tankd"
author = "the tankd developers"
copyright = "the tankd developers, MIT licence"
release = daemon.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "config_reference",
]

source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "_ext", "README.md"]

myst_heading_anchors = 3
# straight quotes: the configuration reference quotes TOML values
smartquotes = False
myst_enable_extensions = ["deflist"]

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_ivar = True

html_theme = "alabaster"
html_title = f"tankd {release}"
html_theme_options = {"page_width": "1180px", "sidebar_width": "240px"}


def _drop_field_aliases(
    app: object, what: str, name: str, obj: object, options: object, lines: list[str]
) -> None:
    """A named tuple's fields are described in its class docstring: drop the generated
    "Alias for field number N" of each field."""
    if lines and lines[0].startswith("Alias for field number"):
        lines.clear()


def setup(app: Any) -> None:
    """Hooks of this site's own."""
    app.connect("autodoc-process-docstring", _drop_field_aliases)
