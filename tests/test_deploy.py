"""The example configuration files against the settings declarations they are written from."""

from __future__ import annotations

import dataclasses
import subprocess
import tomllib
from pathlib import Path
from typing import Any

import pytest
from hil import tankd

from daemon.config import ConfigError, Section, load_section, setting
from daemon.service.example_config import (
    ARRAY_TABLES,
    DEPLOYED,
    render_emulator,
    render_tankd,
    tankd_tables,
)

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


@pytest.mark.parametrize(
    "name, render", [("tankd.toml", render_tankd), ("emulator.toml", render_emulator)]
)
def test_the_deploy_files_are_the_declarations_written_out(name: str, render: Any) -> None:
    text = (DEPLOY / name).read_text()
    assert text == render(), f"deploy/{name} is stale: regenerate it with `tankd config`"
    assert max(len(line) for line in text.splitlines()) <= 110


def _table(data: dict[str, Any], dotted: str) -> dict[str, Any]:
    for part in dotted.split("."):
        data = data[part]
    return data


def test_every_value_in_tankd_toml_parses_back_to_the_declared_default() -> None:
    # the file read by tomllib (not the renderer) against each field's default: a literal the
    # renderer wrote wrong, or a key missing, fails here
    data = tomllib.loads((DEPLOY / "tankd.toml").read_text())
    text = (DEPLOY / "tankd.toml").read_text()
    for table in tankd_tables():
        for f in dataclasses.fields(table.cls):
            key = f"{table.name}.{f.name}"
            if f.default is dataclasses.MISSING or f.default is None:
                continue  # a sub-table, or a key listed commented out as an example
            if table.commented:
                assert f"# {f.name} = " in text.split(f"# [{table.name}]", 1)[1], key
                continue
            expected = DEPLOYED[key][0] if key in DEPLOYED else f.default
            got: Any = load_section(table.cls, _table(data, table.name), table.name)
            assert getattr(got, f.name) == expected, key


def test_each_description_is_written_next_to_its_key() -> None:
    text = (DEPLOY / "tankd.toml").read_text()
    flat = " ".join(line.rsplit(" # ", 1)[-1].strip() for line in text.splitlines())
    for table in tankd_tables():
        for f in dataclasses.fields(table.cls):
            decl = f.metadata.get("setting")
            if decl is not None and f"{table.name}.{f.name}" not in (
                "driver.fmu.faults",
                "driver.fmu.plant",
                "driver.fmu.changes",
                "driver.fmu.variables",
                "driver.fmu.parameters",
            ):
                assert " ".join(decl.doc.split()) in " ".join(flat.split()), f.name


def test_every_settings_section_of_a_run_is_in_the_file() -> None:
    import daemon.service.settings  # noqa: F401 - imports every section a run reads
    from drivers.emulator_settings import EmulatorSettings

    def subclasses(cls: type[Section]) -> set[type[Section]]:
        found: set[type[Section]] = set()
        for sub in cls.__subclasses__():
            found |= {sub, *subclasses(sub)}
        return found

    written: set[type] = {t.cls for t in tankd_tables()} | {EmulatorSettings}
    # sub-tables of declared keys ([driver.fmu.sensor]) are written inside their table
    written |= {
        f.default_factory
        for t in tankd_tables()
        for f in dataclasses.fields(t.cls)
        if isinstance(f.default_factory, type) and issubclass(f.default_factory, Section)
    }
    written |= {cls for cls, _ in ARRAY_TABLES.values()}
    declared = {
        c
        for c in subclasses(Section)
        if c.SECTION and c.__module__.split(".")[0] in ("daemon", "drivers")
    }
    assert declared <= written, declared - written


def test_tankd_config_prints_the_file() -> None:
    out = subprocess.run(tankd("config"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout == (DEPLOY / "tankd.toml").read_text()


@dataclasses.dataclass(frozen=True)
class _Demo(Section):
    SECTION = "demo"

    n: int = setting(3, lo=1, hi=5, doc="a count")
    x: float = setting(-1.0, lo=0.0, lo_open=True, also=(-1.0,), unit="s", doc="a time")
    t: tuple[float, float] = setting((0.1, 0.2), lo=0.0, hi=1.0, doc="two shares")


@pytest.mark.parametrize(
    "table, message",
    [
        ({"n": 0}, "demo.n = 0 is not allowed: a value in [1, 5]"),
        ({"n": 6}, "demo.n = 6 is not allowed: a value in [1, 5]"),
        ({"x": 0.0}, "demo.x = 0.0 is not allowed: -1.0 or a value > 0 s"),
        ({"t": [0.5, 1.5]}, "demo.t = (0.5, 1.5) is not allowed: a value in [0, 1]"),
        ({"n": 2.5}, "demo.n = 2.5 has the wrong type: expected a whole number"),
        ({"m": 1}, "unknown key(s) demo.m; allowed keys in [demo]: n, t, x"),
    ],
)
def test_a_declared_bound_names_key_value_and_range(table: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_section(_Demo, table, "demo")
    assert str(err.value) == message


def test_values_on_and_inside_the_declared_bounds_are_kept() -> None:
    # brute force over a grid against the plain comparison the declaration stands for
    for n in range(-2, 9):
        for x in (-1.0, -0.5, 0.0, 1e-9, 2.0):
            ok = 1 <= n <= 5 and (x == -1.0 or x > 0.0)
            try:
                got = _Demo(n=n, x=x)
            except ConfigError:
                assert not ok, (n, x)
            else:
                assert ok and (got.n, got.x) == (n, x), (n, x)
