"""Which FMU variables are the plant's signals and parameters, and what the FMU's archive offers.

``[driver.fmu.variables]`` and ``[driver.fmu.parameters]``: any FMI 2.0 FMU of the three
tanks can be the plant once its variables are named: the three levels (outputs), the pump
input, optionally an overflow flag and the start levels, each a name or ``{name, scale,
offset}`` with ``tankd value = FMU value * scale + offset`` (levels in cm: ``scale =
0.01``; the input as a 0-100 % duty of 0-1 V: ``scale = 0.01``). The defaults are the
project FMU's names. :func:`bind` checks the mapping against the model description
(names, types, causality, variability) and the FMU's own parameters
(``[driver.fmu.parameters]``, set before initialisation), decides which
:class:`~daemon.model.PlantParams` fields the FMU has (only those are set), and raises
:class:`~daemon.config.ConfigError` naming the key for anything it cannot use.
:func:`read_description` and :func:`choose_interface` check the archive itself (FMI 2.0,
the interface asked for, its binary for this platform).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fmpy.model_description import ModelDescription, ScalarVariable

from daemon.config import ConfigError, load_section
from daemon.model import PlantParams
from drivers.fmi import Interface
from drivers.plant_changes import PLANT_FIELDS, PlantChange, fmu_values

__all__ = ["Signal", "VariableSettings", "Binding", "bind", "read_description", "choose_interface"]

#: the project FMU's integrator sub-steps parameter (set from ``substeps`` where the FMU has it)
SUBSTEPS_VARIABLE = "nSubsteps"
_PROJECT_START = ("H1_start", "H2_start", "H3_start")


@dataclass(frozen=True)
class Signal:
    """One tankd signal on one FMU variable: ``tankd value = FMU value * scale + offset``."""

    name: str
    scale: float = 1.0
    offset: float = 0.0

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("name = '' is not allowed: the FMU variable's name")
        if not (self.scale != 0 and math.isfinite(self.scale)):
            raise ValueError(f"scale = {self.scale!r} is not allowed: a finite number other than 0")

    @classmethod
    def from_table(cls, value: Any, key: str) -> Signal:
        """A variable name, or a table ``{name, scale, offset}``."""
        if isinstance(value, str):
            return load_section(cls, {"name": value}, key)
        if isinstance(value, Mapping):
            return load_section(cls, value, key)
        raise ConfigError(
            f"{key} = {value!r} has the wrong type: expected a variable name or a table "
            "{name = ..., scale = ..., offset = ...}"
        )

    def to_fmu(self, x: float) -> float:
        """The FMU's value for tankd value ``x``."""
        return (x - self.offset) / self.scale


@dataclass(frozen=True)
class VariableSettings:
    """``[driver.fmu.variables]``.

    Attributes:
        levels: the three level outputs, top tank first (default the project's ``H1..H3``, m).
        input: the pump input (default ``u``, V).
        overflow: a Boolean, Integer or Real output that is true (non-zero) while a tank
            overflows; None (default): ``overflow`` where the FMU has it; ``""``: none.
        start_levels: three parameters (or variables with a settable start) that take the
            start levels; None (default): ``H1_start..H3_start`` where the FMU has them.
    """

    levels: tuple[Signal, Signal, Signal] = (Signal("H1"), Signal("H2"), Signal("H3"))
    input: Signal = Signal("u")
    overflow: str | None = None
    start_levels: tuple[Signal, Signal, Signal] | None = None


@dataclass
class Binding:
    """The mapping resolved against one model description."""

    levels: tuple[ScalarVariable, ScalarVariable, ScalarVariable]
    level_signals: tuple[Signal, Signal, Signal]
    input: ScalarVariable
    input_signal: Signal
    overflow: ScalarVariable | None
    start: tuple[tuple[ScalarVariable, Signal], ...] | None
    #: the FMU variable behind each PlantParams FMU name it has (``kq``, ``C1``, ...)
    plant_vars: dict[str, ScalarVariable]
    #: the PlantParams fields the FMU has (all of their FMU names)
    plant_fields: tuple[str, ...]
    #: ``[driver.fmu.parameters]`` as variables and checked values
    parameters: dict[ScalarVariable, Any]
    substeps: ScalarVariable | None
    #: every tunable Real parameter by name (for changes)
    tunable: dict[str, ScalarVariable] = field(default_factory=dict)

    def start_values(
        self, plant: PlantParams, h0: tuple[float, float, float] | None, substeps: int
    ) -> dict[ScalarVariable, Any]:
        """What to set before initialisation: plant fields the FMU has, parameters, sub-steps,
        start levels."""
        out: dict[ScalarVariable, Any] = {}
        for name in self.plant_fields:
            for fmu_name, value in fmu_values(name, getattr(plant, name)).items():
                out[self.plant_vars[fmu_name]] = value
        if self.substeps is not None:
            out[self.substeps] = substeps
        out.update(self.parameters)
        if h0 is not None and self.start is not None:
            for (var, sig), h in zip(self.start, h0):
                out[var] = sig.to_fmu(h)
        return out


def _listing(variables: list[ScalarVariable], limit: int = 12) -> str:
    names = [v.name for v in variables]
    return (
        ", ".join(names[:limit]) + (f", ... ({len(names)} in all)" if len(names) > limit else "")
        or "none"
    )


class _Checker:
    def __init__(self, md: ModelDescription, where: str) -> None:
        self.vars = {v.name: v for v in md.modelVariables}
        self.md = md
        self.where = where

    def of(self, causality: str) -> list[ScalarVariable]:
        return [v for v in self.md.modelVariables if v.causality == causality]

    def get(
        self, name: str, key: str, default: bool, causality: str, types: tuple[str, ...]
    ) -> ScalarVariable:
        var = self.vars.get(name)
        if var is None:
            hint = (
                f"the FMU's {causality}s: {_listing(self.of(causality))}"
                if causality != "parameter"
                else f"its parameters: {_listing(self.of('parameter'))}"
            )
            how = (
                f" (the default of {key}): name the FMU's own in [driver.fmu.variables]"
                if default
                else ""
            )
            raise ConfigError(
                f"{key} = {name!r}: {self.where} has no variable {name!r}{how}; {hint}"
            )
        if var.type not in types:
            raise ConfigError(
                f"{key} = {name!r}: {self.where}'s {name} is of type {var.type}, not "
                f"{' or '.join(types)}"
            )
        return var

    def output(self, sig: Signal, key: str, default: bool) -> ScalarVariable:
        var = self.get(sig.name, key, default, "output", ("Real",))
        if var.causality != "output":
            raise ConfigError(
                f"{key} = {sig.name!r}: {self.where}'s {sig.name} has causality {var.causality!r}, "
                f"not 'output'; its outputs: {_listing(self.of('output'))}"
            )
        return var


def _settable_start(var: ScalarVariable) -> bool:
    return (var.causality == "parameter" and var.variability in ("fixed", "tunable")) or (
        var.initial in ("exact", "approx")
        and var.variability != "constant"
        and var.causality != "independent"
    )


def bind(
    md: ModelDescription,
    where: str,
    variables: VariableSettings,
    parameters: Mapping[str, Any],
    plant_overrides: Mapping[str, Any],
    changes: tuple[PlantChange, ...],
) -> Binding:
    """Resolve ``[driver.fmu.variables]`` and ``[driver.fmu.parameters]`` against ``md``.

    ``where`` names the FMU in messages. ``plant_overrides`` and ``changes`` are checked to
    be things the FMU has (a ``[driver.fmu.plant]`` field it lacks cannot be honoured).
    """
    ck = _Checker(md, where)
    levels, inp = _levels_and_input(ck, variables)
    overflow = _overflow(ck, variables.overflow)
    start = _start(ck, variables.start_levels)
    plant_vars, plant_fields = _plant(ck, plant_overrides)
    substeps = ck.vars.get(SUBSTEPS_VARIABLE)
    substeps = substeps if substeps is not None and substeps.causality == "parameter" else None
    reserved = {
        **{n: "[driver.fmu.plant]" for n in plant_vars},
        **({SUBSTEPS_VARIABLE: "driver.fmu.substeps"} if substeps is not None else {}),
        **{v.name: "driver.fmu.h0 (through the mapped start levels)" for v, _ in (start or ())},
        inp.name: "the loop (the mapped input)",
    }
    params = {_param(ck, name, value, reserved): value for name, value in parameters.items()}
    params = {
        var: _checked_value(var, value, f"driver.fmu.parameters.{var.name}")
        for var, value in params.items()
    }
    tunable = {
        v.name: v for v in ck.of("parameter") if v.variability == "tunable" and v.type == "Real"
    }
    _check_changes(changes, plant_fields, plant_vars, tunable, where)
    return Binding(
        levels=levels,
        level_signals=variables.levels,
        input=inp,
        input_signal=variables.input,
        overflow=overflow,
        start=start,
        plant_vars=plant_vars,
        plant_fields=plant_fields,
        parameters=params,
        substeps=substeps,
        tunable=tunable,
    )


def _levels_and_input(
    ck: _Checker, variables: VariableSettings
) -> tuple[tuple[ScalarVariable, ScalarVariable, ScalarVariable], ScalarVariable]:
    """The three level outputs and the pump input, checked."""
    defaults = VariableSettings()
    sigs = variables.levels
    default = sigs == defaults.levels
    levels = (
        ck.output(sigs[0], "driver.fmu.variables.levels[0]", default),
        ck.output(sigs[1], "driver.fmu.variables.levels[1]", default),
        ck.output(sigs[2], "driver.fmu.variables.levels[2]", default),
    )
    key = "driver.fmu.variables.input"
    inp = ck.get(variables.input.name, key, variables.input == defaults.input, "input", ("Real",))
    if inp.causality != "input":
        raise ConfigError(
            f"{key} = {inp.name!r}: {ck.where}'s {inp.name} has causality "
            f"{inp.causality!r}, not 'input'; its inputs: {_listing(ck.of('input'))}"
        )
    return levels, inp


def _overflow(ck: _Checker, name: str | None) -> ScalarVariable | None:
    """The overflow flag: the named output, ``overflow`` where the FMU has it (None), or none."""
    if name is None:
        candidate = ck.vars.get("overflow")
        return candidate if candidate is not None and candidate.causality == "output" else None
    if not name:
        return None
    key = "driver.fmu.variables.overflow"
    var = ck.get(name, key, False, "output", ("Boolean", "Integer", "Real"))
    if var.causality != "output":
        raise ConfigError(f"{key} = {var.name!r}: causality {var.causality!r}, not 'output'")
    return var


def _plant(
    ck: _Checker, plant_overrides: Mapping[str, Any]
) -> tuple[dict[str, ScalarVariable], tuple[str, ...]]:
    """The FMU's parameters of PlantParams names, and the fields it has all of."""
    plant_vars = {
        n: v for n, v in ck.vars.items() if v.causality == "parameter" and _is_plant_name(n)
    }
    plant_fields = tuple(
        f
        for f in PLANT_FIELDS
        if all(n in plant_vars for n in fmu_values(f, getattr(PlantParams(), f)))
    )
    for name in plant_overrides:
        if name in PLANT_FIELDS and name not in plant_fields:
            raise ConfigError(
                f"driver.fmu.plant.{name}: {ck.where} has no parameter for the plant's {name}, "
                "so the simulated plant cannot take it; set the FMU's own parameters in "
                f"[driver.fmu.parameters] ({_listing(ck.of('parameter'))})"
            )
    return plant_vars, plant_fields


def _is_plant_name(name: str) -> bool:
    return name in PLANT_FIELDS or (name[:-1] in ("alpha", "C") and name[-1:] in ("1", "2", "3"))


def _start(
    ck: _Checker, mapped: tuple[Signal, Signal, Signal] | None
) -> tuple[tuple[ScalarVariable, Signal], ...] | None:
    if mapped is None:
        if all(n in ck.vars for n in _PROJECT_START):
            return tuple((ck.vars[n], Signal(n)) for n in _PROJECT_START)
        return None
    out = []
    for i, sig in enumerate(mapped):
        key = f"driver.fmu.variables.start_levels[{i}]"
        var = ck.get(sig.name, key, False, "parameter", ("Real",))
        if not _settable_start(var):
            raise ConfigError(
                f"{key} = {sig.name!r}: {ck.where}'s {sig.name} has no settable start value "
                f"(causality {var.causality!r}, variability {var.variability!r}, initial "
                f"{var.initial!r})"
            )
        out.append((var, sig))
    return tuple(out)


def _param(ck: _Checker, name: str, value: Any, reserved: Mapping[str, str]) -> ScalarVariable:
    """The FMU parameter ``name`` of ``[driver.fmu.parameters]``, checked."""
    key = f"driver.fmu.parameters.{name}"
    if name in reserved:
        raise ConfigError(
            f"{key}: {ck.where}'s {name} is set by tankd from {reserved[name]}; set it there"
        )
    var = ck.vars.get(name)
    if var is None:
        raise ConfigError(
            f"{key}: {ck.where} has no variable {name!r}; its parameters: "
            f"{_listing(ck.of('parameter'))}"
        )
    if var.causality != "parameter" or var.variability not in ("fixed", "tunable"):
        raise ConfigError(
            f"{key}: {ck.where}'s {name} is not a parameter one may set (causality "
            f"{var.causality!r}, "
            f"variability {var.variability!r}); its parameters: {_listing(ck.of('parameter'))}"
        )
    return var


def _checked_value(var: ScalarVariable, value: Any, key: str) -> Any:
    kind = var.type
    ok = {
        "Real": isinstance(value, (int, float))
        and not isinstance(value, bool)
        and math.isfinite(value),
        "Integer": isinstance(value, int) and not isinstance(value, bool),
        "Enumeration": isinstance(value, int) and not isinstance(value, bool),
        "Boolean": isinstance(value, bool),
        "String": isinstance(value, str),
    }.get(kind, False)
    if not ok:
        want = {
            "Real": "a finite number",
            "Integer": "a whole number",
            "Enumeration": "a whole number (the item)",
            "Boolean": "true or false",
            "String": "a string",
        }.get(kind, f"a value of type {kind}")
        raise ConfigError(
            f"{key} = {value!r} is not allowed: the FMU's {var.name} is of type {kind}: give {want}"
        )
    return float(value) if kind == "Real" else value


def _check_changes(
    changes: tuple[PlantChange, ...],
    plant_fields: tuple[str, ...],
    plant_vars: Mapping[str, Any],
    tunable: Mapping[str, ScalarVariable],
    where: str,
) -> None:
    for i, ch in enumerate(changes):
        for name in ch.values:
            key = f"driver.fmu.changes[{i}].{name}"
            if name in PLANT_FIELDS:
                if name not in plant_fields:
                    raise ConfigError(
                        f"{key}: {where} has no parameter for the plant's {name}; change its own "
                        "tunable "
                        f"parameters instead ({', '.join(tunable) or 'it has none'})"
                    )
                lacking = [n for n in fmu_values(name, ch.values[name]) if n not in tunable]
                if lacking:
                    raise ConfigError(
                        f"{key}: {where}'s {', '.join(lacking)} cannot change during a run (not "
                        "tunable)"
                    )
            elif name in plant_vars:
                raise ConfigError(
                    f"{key}: {name} is the plant parameter behind [driver.fmu.plant]; change that "
                    f"(e.g. C = [...] for C1..C3)"
                )
            elif name not in tunable:
                raise ConfigError(
                    f"unknown key {key}; allowed in driver.fmu.changes[{i}]: at_s, ramp_s, the "
                    "plant "
                    f"parameters the FMU has ({', '.join(plant_fields) or 'none'}) and its tunable "
                    "Real "
                    f"parameters ({', '.join(n for n in tunable if n not in plant_vars) or 'none'})"
                )


# ---------------------------------------------------------------- the archive


def read_description(path: Path) -> ModelDescription:
    """The model description, checked by fmpy against the FMI 2.0 schema (its version first: fmpy
    would check another version's description against that version's schema)."""
    import xml.etree.ElementTree as ET
    import zipfile

    from fmpy import read_model_description

    try:
        with zipfile.ZipFile(path) as zf:
            version = ET.fromstring(zf.read("modelDescription.xml")).get("fmiVersion")
        if version != "2.0":
            raise ConfigError(
                f"driver.fmu.fmu = {str(path)!r} is an FMI {version} FMU; tankd runs FMI 2.0 FMUs "
                "only"
            )
        return read_model_description(str(path))
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(
            f"driver.fmu.fmu = {str(path)!r} is not an FMU one can read: {exc}"
        ) from None


def choose_interface(md: ModelDescription, path: Path, wanted: Interface) -> Interface:
    """The requested interface present and its binary for this platform in the archive."""
    import zipfile

    from fmpy import platform, sharedLibraryExtension

    offered = {Interface.CO_SIMULATION: md.coSimulation, Interface.MODEL_EXCHANGE: md.modelExchange}
    if wanted is Interface.AUTO:
        chosen = (
            Interface.CO_SIMULATION if md.coSimulation is not None else Interface.MODEL_EXCHANGE
        )
    else:
        chosen = wanted
    part = offered[chosen]
    if part is None:
        have = [i.value for i, p in offered.items() if p is not None]
        raise ConfigError(
            f"driver.fmu.interface = {wanted.value!r}: {path.name} offers "
            f"{' and '.join(have) or 'neither'}"
            f" (FMI 2.0 Co-Simulation or Model Exchange); choose one of those or 'auto'"
        )
    binary = f"binaries/{platform}/{part.modelIdentifier}{sharedLibraryExtension}"
    with zipfile.ZipFile(path) as zf:
        binaries = sorted(
            n for n in zf.namelist() if n.startswith("binaries/") and not n.endswith("/")
        )
    if binary not in binaries:
        raise ConfigError(
            f"driver.fmu.fmu = {str(path)!r} has no binary for this platform ({binary}); it holds "
            f"{', '.join(binaries) or 'no binaries'}: export it for {platform} or compile its "
            "sources"
        )
    return chosen
