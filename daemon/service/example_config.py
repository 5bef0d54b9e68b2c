"""``tankd config``: the example configuration files, written from the settings declarations.

``deploy/tankd.toml`` and ``deploy/emulator.toml`` are this module's output: every key of
every section, with its default and its description, comes from the key's one declaration
(:func:`daemon.config.setting`), so the files cannot drift from the code (a test compares
them with :func:`render_tankd` and :func:`render_emulator`). What is not one key's
declaration lives here: each table's one-line description, the sub-tables of
``[driver.fmu]`` whose keys are open-ended (FMU parameters, plant parameters, fault and
change entries), and the values the deployed example sets on purpose away from the default.

    tankd config > deploy/tankd.toml
    tankd config --emulator > deploy/emulator.toml
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import json
import textwrap
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from daemon.config import Setting, declaration
from drivers.fmu_faults import FaultSpec

__all__ = ["add_arguments", "main", "render_tankd", "render_emulator", "DEPLOYED"]

#: the column at which a key's comment starts, and the longest line
_COLUMN, _WIDTH = 27, 100

#: values the deployed example sets away from the default: key -> (value, why)
DEPLOYED: dict[str, tuple[Any, str]] = {
    "loop.realtime_priority": (20, "here 20, which the unit's CAP_SYS_NICE allows"),
    "recorder.fsync": (True, "here true for a deployed service; the default is false"),
}

_TANKD_HEADER = """\
# tankd example configuration: every key, with its default unless noted.
# Command-line flags of `tankd run` override these values. Unknown tables or keys and
# bad values are rejected at start with a message naming key, value and what is allowed
# (exit code 2). This file is written by `tankd config` from the settings declarations.
"""

_EMULATOR_HEADER = """\
# tankd emulate --config deploy/emulator.toml: the board emulator (an MT-BOARD served from the FMU
# plant). Every key is optional; the values here are the defaults. Flags: --link PATH | --tcp PORT,
# --lockstep, --faults SPEC, --levels H1,H2,H3, --trace FILE. Written by `tankd config --emulator`.
"""

_EMULATOR_FOOTER = """
# [plant] (optional): the plant parameters, as in tankd.toml
# [driver.fmu.plant] (optional): the emulated plant's own parameters over [plant], as in tankd.toml,
#   so that one file gives `tankd run` its model ([plant]) and the emulator a plant that differs
# [[driver.fmu.changes]] (optional): changes of the emulated plant from board time at_s on (ramp_s:
#   linearly over that long), as in tankd.toml; each is a plant_change line in the --trace file.
# [driver.fmu.variables], [driver.fmu.parameters] and [driver.fmu] interface, me_solver, me_rtol
#   (optional): the FMU's mapping, as in tankd.toml.
# [driver.fmu.sensor] and [driver.fmu.pump] (optional): the rig's level sensors (ADC bits,
#   range_m, delay_cycles, bias_m: the board's counts convert what they show) and the pump's lag
#   (tau_s), as in tankd.toml. The other [driver.fmu] keys (noise, sensor faults, h0, fmu,
#   substeps) are the FMU driver's, not the board's.
"""

#: the sub-tables of [driver.fmu] with open-ended keys, by key
_BLOCKS: dict[str, str] = {
    "driver.fmu.variables": """\
[driver.fmu.variables]     # which FMU variables are the plant's signals: a name, or {name, scale,
                           # offset}: tankd value = FMU value * scale + offset (cm: scale = 0.01)
levels = ["H1", "H2", "H3"]  # the three level outputs, top tank first (m after scaling)
input = "u"                # the pump input (V after scaling; a 0-100 % duty of 0-1 V:
                           # {name = "duty", scale = 0.01})
# overflow = "overflow"    # an output true (non-zero) while a tank overflows; default "overflow"
#                          # where the FMU has it, "" = none (loop.high_limit still stops the pump)
# start_levels = ["H1_start", "H2_start", "H3_start"]  # parameters taking the start levels (scaled
#                          # as levels); default those names where the FMU has them
""",
    "driver.fmu.parameters": """\
[driver.fmu.parameters]    # the FMU's own parameters, set before initialisation, checked against
                           # its model description (name, causality parameter, type), e.g. gain =
                           # 9.78e-5. The [plant] parameters are set by name where the FMU has them
""",
    "driver.fmu.plant": """\
[driver.fmu.plant]         # the simulated plant's own parameters: any [plant] key, over [plant]
                           # for the FMU only ([plant] stays the controller's model: designs, set
                           # point equilibria, the clamp); empty = the FMU runs [plant]. E.g.
                           # kq = 9.4e-5, u0 = 0.40, C = [1.1e-4, 7.6e-5, 8.2e-5]
""",
    "driver.fmu.changes": """\
# [[driver.fmu.changes]]   # a change of the simulated plant during the run: any number of these
# at_s = 150.0             # from this plant time (s) on ...
# ramp_s = 0.0             # ... over this long (s), linearly from the value in force (0: at once;
#                          # a drift: ramp_s = 60.0 with kq = 6.8e-5, the pump gain -30 % in 1 min)
# kq = 6.8e-5              # any [plant] keys the FMU has with their new values (C = [...] for the
#                          # outflows), or the FMU's own tunable Real parameters (gain = 6.8e-5)
""",
}


def array_lines(name: str, cls: type, doc: str) -> list[str]:
    """An array of tables, commented out: ``# [[name]]`` and each declared key of ``cls``
    (its example, or ``key = default``)."""
    lines = commented_line(f"[[{name}]]", doc, commented=True)
    for f in dataclasses.fields(cls):
        decl = declaration(f)
        if decl is None:
            raise TypeError(f"{name}.{f.name} has no declaration: declare it with setting()")
        text = decl.example or f"{f.name} = {toml_value(_default(f))}"
        lines += commented_line(text, decl.doc, commented=True)
    return lines


@dataclass(frozen=True)
class Table:
    """One table of an example file: its name, settings class, description and form.

    ``commented`` lists every key commented out (a table whose defaults are the code's).
    """

    name: str
    cls: type
    doc: str = ""
    commented: bool = False


def toml_value(value: Any) -> str:
    """``value`` as a TOML literal."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, enum.Enum):
        return toml_value(value.value)
    if isinstance(value, (str, Path)):
        return json.dumps(str(value), ensure_ascii=False)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, (int, float)):
        return repr(value)
    raise TypeError(f"no TOML literal for {value!r}")


def commented_line(text: str, doc: str, commented: bool = False) -> list[str]:
    """``text`` with ``doc`` as its comment from :data:`_COLUMN` on, wrapped within :data:`_WIDTH`.

    ``commented`` comments the line out (and the continuation lines) for a listed-only key.
    """
    lead = "# " if commented else ""
    first = f"{lead}{text}".ljust(_COLUMN - 1)
    if not doc:
        return [first.rstrip()]
    indent = ("#" if commented else "").ljust(_COLUMN - 1)
    width = max(_WIDTH - len(first) - 3, 30)
    chunks = textwrap.wrap(doc, width=width, break_on_hyphens=False)
    rest = textwrap.wrap(" ".join(chunks[1:]), width=_WIDTH - _COLUMN - 2, break_on_hyphens=False)
    return [f"{first} # {chunks[0]}"] + [f"{indent} # {c}" for c in rest]


def _key_doc(decl: Setting, note: str) -> str:
    doc = decl.doc + (f"; {decl.flag}" if decl.flag else "")
    return f"{doc} ({note})" if note else doc


def table_lines(table: Table) -> Iterator[str]:
    """The lines of one table: its header, then each declared key (sub-tables last)."""
    header = f"[{table.name}]"
    yield from commented_line(header, table.doc, table.commented)
    blocks = []
    for f in dataclasses.fields(table.cls):
        decl, key = declaration(f), f"{table.name}.{f.name}"
        if decl is None:
            raise TypeError(f"{key} has no declaration: declare it with daemon.config.setting")
        if key in _BLOCKS:
            blocks.append(_BLOCKS[key])
            continue
        default = _default(f)
        if dataclasses.is_dataclass(default) and getattr(default, "SECTION", "") == key:
            # a sub-table of declared keys: rendered as a table of its own
            blocks.append("\n".join(table_lines(Table(key, type(default), decl.doc))))
            continue
        value, note = DEPLOYED.get(key, (_default(f), ""))
        if decl.example:
            yield from commented_line(decl.example, _key_doc(decl, note), commented=True)
        else:
            yield from commented_line(
                f"{f.name} = {toml_value(value)}", _key_doc(decl, note), table.commented
            )
    for block in blocks:
        yield ""
        yield from block.rstrip("\n").split("\n")


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    assert f.default_factory is not dataclasses.MISSING, f.name
    return f.default_factory()


#: the one-line description of each table that has one (its keys describe themselves)
_TABLE_DOCS = {
    "controller.adp": "the ADP-MPC design (computed once per set point, cached) and its online "
    "step",
    "controller.nmpc": "the NMPC baseline (solves the problem of [controller.adp])",
    "estimator": "offset-free control on a plant that differs from [plant] (docs/offset-free.md)",
    "driver.fmu": "the simulated plant: an FMI 2.0 FMU",
    "driver.serial": "the MT-BOARD behind a serial port",
    "live": "live view in Foxglove over WebSocket (docs/operations.md)",
    "metrics": "Prometheus metrics (tankd_*) in the text format at http://HOST:PORT/metrics",
    "cluster": "the Dask cluster of 'tankd campaign' and 'tankd certify' (a run ignores it)",
}
#: the tables listed commented out: their defaults are the controllers' own
_COMMENTED = ("controller.adp", "controller.nmpc")


def tankd_tables() -> list[Table]:
    """The tables of ``deploy/tankd.toml`` in file order ([controller] and [plant] aside)."""
    from daemon.cluster import ClusterSettings
    from daemon.control.adp_settings import AdpSettings
    from daemon.control.fixed import FixedSettings
    from daemon.control.nmpc import NmpcSettings
    from daemon.estimation.estimator import EstimatorSettings
    from daemon.logs.recorder_settings import RecorderSettings
    from daemon.rt.settings import LoopSettings
    from daemon.service.live import LiveSettings
    from daemon.service.prom import MetricsSettings
    from daemon.service.settings import ServiceSettings
    from drivers.fmu_settings import FmuSettings
    from drivers.serial_settings import SerialSettings

    classes: list[tuple[str, type]] = [
        ("service", ServiceSettings),
        ("loop", LoopSettings),
        ("controller.adp", AdpSettings),
        ("controller.nmpc", NmpcSettings),
        ("controller.fixed", FixedSettings),
        ("estimator", EstimatorSettings),
        ("driver.fmu", FmuSettings),
        ("driver.serial", SerialSettings),
        ("recorder", RecorderSettings),
        ("live", LiveSettings),
        ("metrics", MetricsSettings),
        ("cluster", ClusterSettings),
    ]
    return [Table(n, c, _TABLE_DOCS.get(n, ""), n in _COMMENTED) for n, c in classes]


def _controller_lines() -> list[str]:
    from daemon.control.registry import CONTROLLERS
    from daemon.service.settings import DEFAULT_CONTROLLER

    return [
        "[controller]",
        *commented_line(
            f"name = {toml_value(DEFAULT_CONTROLLER)}", f"{', '.join(CONTROLLERS)}; --controller"
        ),
        "",
        "# The controllers' own tables. [controller.adp] and [controller.nmpc] are listed",
        "# commented out with their defaults: uncomment what you change (each controller",
        "# rejects unknown keys by name).",
    ]


def _plant_lines() -> list[str]:
    from daemon.model import PlantParams

    lines = commented_line(
        "[plant]",
        "the three-tank plant (docs/plant.md): the controller's model; "
        "the FMU runs these too, with [driver.fmu.plant] over them",
    )
    for f in dataclasses.fields(PlantParams):
        lines.append(f"{f.name} = {toml_value(f.default)}")
    return lines


def render_tankd() -> str:
    """The text of ``deploy/tankd.toml``."""
    parts = [_TANKD_HEADER.rstrip("\n")]
    for table in tankd_tables():
        if table.name == "controller.adp":
            parts.append("\n".join(_controller_lines()))
        parts.append("\n".join(table_lines(table)))
    parts.append("\n".join(_plant_lines()))
    return "\n\n".join(parts) + "\n"


def render_emulator() -> str:
    """The text of ``deploy/emulator.toml``."""
    from drivers.emulator_settings import EmulatorSettings

    body = "\n".join(table_lines(Table("emulator", EmulatorSettings)))
    return f"{_EMULATOR_HEADER}\n{body}\n{_EMULATOR_FOOTER}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``tankd config``."""
    parser.add_argument(
        "--emulator", action="store_true", help="the emulator's file (deploy/emulator.toml)"
    )


def main(args: argparse.Namespace) -> int:
    """``tankd config``: print the example configuration."""
    print(render_emulator() if args.emulator else render_tankd(), end="")
    return 0


#: the arrays of tables whose keys are declared: name -> (section class, description)
ARRAY_TABLES: dict[str, tuple[type, str]] = {
    "driver.fmu.faults": (FaultSpec, "fault injection (tests): any number of these"),
}
for _name, (_cls, _doc) in ARRAY_TABLES.items():
    _BLOCKS[_name] = "\n".join(array_lines(_name, _cls, _doc))
