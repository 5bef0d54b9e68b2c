"""The configuration reference, generated from the settings declarations at every build.

Every key of ``deploy/tankd.toml`` and ``deploy/emulator.toml`` is declared once with
:func:`daemon.config.setting`; ``tankd config`` writes those files from the declarations
(:mod:`daemon.service.example_config`). This extension writes the reference page from the same
declarations: for each table of the example file, one row per key with its type, default,
unit, allowed values, command-line flag and description, then the table as ``tankd config``
prints it. The few tables whose keys are not declarations (``[controller]``, ``[plant]`` and
the open-ended sub-tables of ``[driver.fmu]``) are read from the example text the same module
writes. The page ``configuration.md`` holds the prose; the generated part is appended to it
when Sphinx reads it, so a key declared tomorrow is in tomorrow's reference.
"""

from __future__ import annotations

import dataclasses
import re
import typing
from collections.abc import Iterable, Iterator
from typing import Any

#: the page the reference is appended to
DOCNAME = "configuration"

#: ``key = value  # comment`` in an example table, commented out or not
_KEY = re.compile(
    r"^(?:# )?(?P<key>[A-Za-z_][A-Za-z0-9_]*) = (?P<value>.*?)(?:\s{2,}# (?P<doc>.*))?$"
)
#: a continuation of the comment above: spaces (or ``#`` and spaces), then ``# text``
_MORE = re.compile(r"^#?\s+# ?(?P<doc>.*)$")


def _escape(text: str) -> str:
    """``text`` for a Markdown table cell: code spans kept, markup characters escaped."""
    parts = text.split("`")
    for i in range(0, len(parts), 2):
        parts[i] = re.sub(r"([\\*_\[\]<>|{}])", r"\\\1", parts[i])
    return "`".join(parts).replace("|", "\\|")


def _code(text: str) -> str:
    """``text`` as one Markdown code span (a cell of the table)."""
    text = text.replace("|", "\\|")
    fence = "``" if "`" in text else "`"
    return f"{fence} {text} {fence}" if fence == "``" else f"`{text}`"


def _type_name(tp: Any) -> str:
    """A readable name of a field's type (``float``, ``list[str]``, ``"a" | "b"``)."""
    if typing.get_origin(tp) is typing.Literal:
        return " \\| ".join(_code(repr(v).replace("'", '"')) for v in typing.get_args(tp))
    text = getattr(tp, "__name__", None) if not typing.get_args(tp) else None
    text = text or str(tp).replace("typing.", "").replace("pathlib.", "")
    return _code(text)


def _declared_rows(name: str, cls: type, blocks: dict[str, str]) -> Iterator[str]:
    """One row per declared key of the table ``name`` (a sub-table's keys from its example)."""
    from daemon.config import declaration
    from daemon.service.example_config import ARRAY_TABLES as arrays
    from daemon.service.example_config import _default, toml_value

    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key, decl = f"{name}.{f.name}", declaration(f)
        if key in arrays:
            doc = f"{arrays[key][1]}: an array of tables, its keys in `[[{key}]]` below"
            yield _row(key, "", _escape(doc), kind="array of tables")
            continue
        if key in blocks:
            yield _table_row(key, blocks[key].splitlines())
            yield from _example_rows(key, blocks[key].splitlines(), header=True)
            continue
        if decl is None:
            raise TypeError(f"{key} has no declaration: declare it with daemon.config.setting")
        sub = f.default_factory
        if isinstance(sub, type) and getattr(sub, "SECTION", "") == key:
            # a sub-table of declared keys ([driver.fmu.sensor]): its row, then its keys'
            yield _row(key, "", _escape(decl.doc), kind="table")
            yield from _declared_rows(key, sub, {})
            continue
        default = decl.example or toml_value(_default(f))
        bounded = decl.lo is not None or decl.hi is not None or decl.allowed or decl.also
        allowed = decl.allowed_text() if bounded else ""
        yield _row(
            key,
            default,
            _escape(decl.doc),
            kind=_type_name(hints.get(f.name, Any)),
            unit=_escape(decl.unit),
            allowed=_escape(allowed),
            flag=_code(decl.flag) if decl.flag else "",
        )


def _row(key: str, default: str, doc: str, **details: str) -> str:
    """One row of a table's key list: key, default, and the description followed by the
    declaration's details (``kind``, ``unit``, ``allowed``, ``flag``: Markdown, "" for none)."""
    labels = {"kind": "type", "unit": "unit", "allowed": "allowed:", "flag": "flag"}
    parts = [f"{labels[k]} {v}" for k, v in details.items() if v]
    text = f"{doc} ({'; '.join(parts)})" if parts else doc
    return f"| {_code(key)} | {_code(default) if default else ''} | {text} |"


def _table_row(key: str, lines: list[str]) -> str:
    """The row of a sub-table with open-ended keys: its header's comment is its description."""
    head = re.match(r"^(?:# )?\[\[?[\w.]+\]\]?\s+# (?P<doc>.*)$", lines[0])
    doc = [head.group("doc").strip()] if head else []
    for line in lines[1:]:
        more = _MORE.match(line)
        if not more or _KEY.match(line):
            break
        doc.append(more.group("doc").strip())
    return _row(key, "", _escape(" ".join(doc)), kind="table")


def _example_rows(
    table: str, lines: Iterable[str], header: bool = False, docs: dict[str, str] | None = None
) -> Iterator[str]:
    """Rows read from example text: ``key = value  # doc`` lines and their continuations.

    With ``header`` the first line is the sub-table's own header, skipped; ``docs`` gives the
    description of a key whose line has no comment.
    """
    rows: list[list[str]] = []
    for i, line in enumerate(lines):
        if header and i == 0:
            continue
        more = _MORE.match(line)
        if more and rows:
            rows[-1][2] += " " + more.group("doc").strip()
            continue
        m = _KEY.match(line)
        if m:
            rows.append([m.group("key"), m.group("value").strip(), (m.group("doc") or "").strip()])
    for key, value, doc in rows:
        doc = doc or (docs or {}).get(key, "")
        yield _row(f"{table}.{key}", value, _escape(doc))


def _plant_docs() -> dict[str, str]:
    """The ``Attributes:`` entries of :class:`daemon.model.PlantParams`'s docstring, by name."""
    from daemon.model import PlantParams

    docs: dict[str, str] = {}
    text = (PlantParams.__doc__ or "").split("Attributes:", 1)[-1]
    name = ""
    for line in text.splitlines():
        m = re.match(r"^\s{8}(?P<names>[\w, ]+): (?P<doc>.*)$", line)
        if m:
            names = [n.strip() for n in m.group("names").split(",")]
            for name in names:
                docs[name] = m.group("doc").strip()
        elif line.strip() and name:
            for n in [k for k, v in docs.items() if v == docs[name]]:
                docs[n] += " " + line.strip()
    return docs


_HEAD = "| key | default | what it does |\n|---|---|---|"


def _section(title: str, doc: str, rows: Iterable[str], example: str) -> str:
    """One table's part of the page: heading, description, key rows, example text."""
    parts = [f"### `[{title}]`", ""]
    if doc:
        parts += [_escape(doc[0].upper() + doc[1:]) + ".", ""]
    parts += [_HEAD, *rows, "", "As `tankd config` prints it:", "", "```toml", example, "```", ""]
    return "\n".join(parts)


def render() -> str:
    """The generated part of the reference page (MyST Markdown)."""
    from daemon.service import example_config as ec
    from drivers.emulator_settings import EmulatorSettings

    blocks = ec._BLOCKS
    out = ["## The daemon's tables (`deploy/tankd.toml`)", ""]
    for table in ec.tankd_tables():
        if table.name == "controller.adp":
            lines = ec._controller_lines()
            rows = _example_rows("controller", lines[:2])
            out.append(_section("controller", "the control law", rows, "\n".join(lines)))
        rows = _declared_rows(table.name, table.cls, blocks)
        example = "\n".join(ec.table_lines(table))
        out.append(_section(table.name, table.doc, rows, example))
    plant = ec._plant_lines()
    plant_rows = _example_rows("plant", plant, header=True, docs=_plant_docs())
    plant_doc = "the plant: the controllers' model; the FMU runs it too, under [driver.fmu.plant]"
    out.append(_section("plant", plant_doc, plant_rows, "\n".join(plant)))
    for name, (cls, doc) in ec.ARRAY_TABLES.items():
        out.append(_section(f"[{name}]", doc, _declared_rows(name, cls, {}), blocks[name]))
    out += ["## The emulator's table (`deploy/emulator.toml`)", ""]
    rows = _declared_rows("emulator", EmulatorSettings, {})
    out.append(_section("emulator", "", rows, ec.render_emulator().rstrip("\n")))
    return "\n".join(out)


def _append(app: Any, docname: str, source: list[str]) -> None:
    if docname == DOCNAME:
        source[0] += "\n\n" + render() + "\n"


def setup(app: Any) -> dict[str, Any]:
    """Register the hook that appends the generated reference to its page."""
    app.connect("source-read", _append)
    return {"parallel_read_safe": True, "parallel_write_safe": True, "version": "1"}
