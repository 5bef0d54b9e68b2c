"""Configuration: typed dataclass sections loaded from TOML with clear errors.

Every section is a frozen dataclass derived from :class:`Section`. Each key is declared once
with :func:`setting`: its type (the annotation), default, bounds, unit, command-line flag and
description. That one declaration serves three readers: :func:`load_section` (type conversion
and unknown keys), the bound checks of :meth:`Section.__post_init__` (which name the key, the
value and what is allowed) and :mod:`daemon.service.example_config`, which writes
``deploy/tankd.toml`` from the declarations. Checks that relate several keys live in a
section's :meth:`Section.validate`, through :func:`check`.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, TypeVar

T = TypeVar("T")

__all__ = [
    "ConfigError",
    "SetpointError",
    "Section",
    "Setting",
    "setting",
    "declaration",
    "load_section",
    "read_toml",
    "check",
    "section_to_dict",
    "apply_listen_flag",
]


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names key, value and fix."""


class SetpointError(ValueError):
    """A set point that the plant cannot hold (not an equilibrium, or out of range).

    Raised by :mod:`daemon.model`; declared here, with the other input errors that end a
    command with exit code 2, so that the command line can catch it without the model.
    """


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file, turning I/O and syntax problems into :class:`ConfigError`."""
    where = f"configuration file {str(path)!r}"
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{where} does not exist; give an existing file with --config") from None
    except IsADirectoryError:
        raise ConfigError(f"{where} is a directory; give a TOML file with --config") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{where} is not a text file (byte {exc.start} is not UTF-8); "
            "give a TOML file with --config"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where} is not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(
            f"{where} cannot be read ({exc.strerror or exc}); "
            "give a readable TOML file with --config"
        ) from None


def apply_listen_flag(table: dict[str, Any], flag: str, value: str | None, example: int) -> None:
    """A listener's ``[HOST:]PORT`` flag (``--live``, ``--metrics``): turn the listener on in
    its ``table`` (``enabled``, ``port`` and, when given, ``host``); None leaves the table.
    ``example`` is the port the error message suggests (the listener's default).

    Raises :class:`ConfigError` for anything but ``PORT``, ``HOST:PORT`` or ``[IPv6]:PORT``.
    """
    if value is None:
        return
    host, sep, port = value.rpartition(":")
    if not port.isdigit() or (sep and not host):
        raise ConfigError(
            f"{flag} {value!r} is not allowed: give PORT or HOST:PORT, e.g. {flag} {example} or "
            f"{flag} 127.0.0.1:{example}"
        )
    table["enabled"] = True
    table["port"] = int(port)
    if host:
        table["host"] = host.strip("[]")


def check(condition: bool, key: str, value: Any, allowed: str) -> None:
    """Raise :class:`ConfigError` for ``key`` unless ``condition`` holds."""
    if not condition:
        raise ConfigError(f"{key} = {value!r} is not allowed: {allowed}")


# --------------------------------------------------------------------------------------
# Declarations


@dataclass(frozen=True)
class Setting:
    """One key's declaration (the type is the field's annotation, the default the field's).

    Attributes:
        doc: what the key does and why one would change it (the example file's comment).
        unit: the unit of the value (``"s"``, ``"m"``, ``"µs"``...), "" for none.
        lo, hi: bounds of the value (of each element for a list); None: unbounded.
        lo_open, hi_open: the bound itself is excluded.
        also: values allowed outside the bounds (``-1`` for "learned", ``0`` for "off").
        allowed: what the error message says is allowed; "" derives it from the bounds.
        flag: the ``tankd run`` flag that overrides the key, "" for none.
        example: the example file's text for a key that is no plain value (a sub-table,
            an array of tables, a key without a default); "" writes ``key = default``.
    """

    doc: str
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    also: tuple[Any, ...] = ()
    allowed: str = ""
    flag: str = ""
    example: str = ""

    def allows(self, value: Any) -> bool:
        """Whether ``value`` (or each of its elements) is within the declared bounds."""
        if isinstance(value, (tuple, list)):
            return all(self.allows(v) for v in value)
        if value in self.also or not isinstance(value, (int, float)):
            return True
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return False
        return self.hi is None or (value < self.hi if self.hi_open else value <= self.hi)

    def allowed_text(self) -> str:
        """The message's "allowed" part: the declared text, or one made from the bounds."""
        if self.allowed:
            return self.allowed
        unit = f" {self.unit}" if self.unit else ""
        parts = [" or ".join(repr(v) for v in self.also)] if self.also else []
        if self.lo is not None and self.hi is not None:
            left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
            parts.append(f"a value in {left}{self.lo:g}, {self.hi:g}{right}{unit}")
        elif self.lo is not None:
            parts.append(f"a value {'>' if self.lo_open else '>='} {self.lo:g}{unit}")
        elif self.hi is not None:
            parts.append(f"a value {'<' if self.hi_open else '<='} {self.hi:g}{unit}")
        return " or ".join(parts) or "a value of the declared type"


def setting(
    default: Any = dataclasses.MISSING,
    *,
    doc: str,
    factory: Callable[[], Any] | None = None,
    **declared: Any,
) -> Any:
    """A dataclass field declaring one key: ``default`` (or ``factory``) and :class:`Setting`'s
    attributes (``doc``, ``unit``, ``lo``, ``hi``, ``also``, ``allowed``, ``flag``...)."""
    meta = {"setting": Setting(doc=doc, **declared)}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def declaration(f: dataclasses.Field[Any]) -> Setting | None:
    """The :class:`Setting` of a dataclass field, None for a field declared without one."""
    return f.metadata.get("setting")


#: the allowed values of each section's ``Literal`` fields, by section class
_CHOICES: dict[type, dict[str, tuple[Any, ...]]] = {}


def _choices(cls: type) -> dict[str, tuple[Any, ...]]:
    """The allowed values of the ``Literal`` fields of ``cls`` (computed once per class)."""
    if cls not in _CHOICES:
        hints = typing.get_type_hints(cls)
        _CHOICES[cls] = {
            name: typing.get_args(tp)
            for name, tp in hints.items()
            if typing.get_origin(tp) is typing.Literal
        }
    return _CHOICES[cls]


class Section:
    """Base of the settings sections: the declared bounds are checked at construction.

    ``SECTION`` is the table's name in messages (``"loop"``, ``"driver.serial"``).
    """

    SECTION: ClassVar[str] = ""

    def __post_init__(self) -> None:
        choices = _choices(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]  # every Section is a dataclass
            decl, value, key = declaration(f), getattr(self, f.name), f"{self.SECTION}.{f.name}"
            if f.name in choices and value not in choices[f.name]:
                check(False, key, value, f"choose one of {', '.join(map(repr, choices[f.name]))}")
            if decl is not None and not decl.allows(value):
                check(False, key, value, decl.allowed_text())
        self.validate()

    def validate(self) -> None:
        """Checks that relate several keys (one key's bounds are declared); none by default."""


# --------------------------------------------------------------------------------------
# Loading


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _wrong(key: str, value: Any, expected: str) -> ConfigError:
    return ConfigError(f"{key} = {value!r} has the wrong type: expected {expected}")


def _coerce_union(value: Any, args: tuple[Any, ...], key: str) -> Any:
    """``value`` as the first of ``args`` that takes it.

    An optional value (``X | None``) that is not None is an ``X``: its own error (an element
    that is not finite, a list of the wrong length) is the message, not "the wrong type".
    """
    if value is None and type(None) in args:
        return None
    candidates = [a for a in args if a is not type(None)]
    if len(candidates) == 1:
        return _coerce(value, candidates[0], key)
    for arg in candidates:
        try:
            return _coerce(value, arg, key)
        except ConfigError:
            continue
    raise _wrong(key, value, " or ".join(_type_name(a) for a in args))


def _coerce_choice(value: Any, tp: Any, key: str) -> Any:
    """A ``Literal`` or an enum: one of the allowed values."""
    if typing.get_origin(tp) is typing.Literal:
        choices = typing.get_args(tp)
        if value in choices:
            return value
    else:
        choices = tuple(m.value for m in tp)
        try:
            return tp(value)
        except ValueError:
            pass
    check(False, key, value, f"choose one of {', '.join(repr(a) for a in choices)}")


def _coerce_sequence(value: Any, tp: Any, key: str) -> Any:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if not isinstance(value, (list, tuple)):
        raise _wrong(key, value, "a list")
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(value) != len(args):
            raise ConfigError(
                f"{key} = {value!r} needs exactly {len(args)} values, got {len(value)}"
            )
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    inner = args[0] if args else Any
    items = [_coerce(v, inner, f"{key}[{i}]") for i, v in enumerate(value)]
    return tuple(items) if origin is tuple else items


def _coerce_table(value: Any, tp: Any, key: str) -> Any:
    """A sub-table: a mapping, a dataclass section, or a type that parses itself."""
    if hasattr(tp, "from_table"):  # a section whose keys are open-ended (any plant parameter)
        return tp.from_table(value, key)
    if not isinstance(value, Mapping):
        raise _wrong(key, value, "a table")
    if dataclasses.is_dataclass(tp):
        return load_section(tp, value, key)  # type: ignore[arg-type]  # tp is a dataclass type
    args = typing.get_args(tp)
    return {k: _coerce(v, args[1], f"{key}.{k}") for k, v in value.items()} if args else dict(value)


def _coerce_number(value: Any, tp: type, key: str) -> Any:
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _wrong(key, value, "a number")
        check(math.isfinite(value), key, value, "the number must be finite")
        return float(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise _wrong(key, value, "a whole number")
    return value


#: plain types: the check and what the message expects
_PLAIN: dict[Any, tuple[Callable[[Any], bool], str]] = {
    bool: (lambda v: isinstance(v, bool), "true or false"),
    str: (lambda v: isinstance(v, str), "a string"),
    Path: (lambda v: isinstance(v, (str, Path)), "a path string"),
}


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """``value`` from TOML as type ``tp``, or a :class:`ConfigError` naming ``key``."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        return _coerce_union(value, typing.get_args(tp), key)
    if origin is typing.Literal or (isinstance(tp, type) and issubclass(tp, enum.Enum)):
        return _coerce_choice(value, tp, key)
    if origin in (tuple, list):
        return _coerce_sequence(value, tp, key)
    if origin is Mapping or dataclasses.is_dataclass(tp) or hasattr(tp, "from_table"):
        return _coerce_table(value, tp, key)
    if tp in (float, int):
        return _coerce_number(value, tp, key)
    if tp in _PLAIN:
        ok, expected = _PLAIN[tp]
        if not ok(value):
            raise _wrong(key, value, expected)
        return Path(value) if tp is Path else value
    if isinstance(value, tp):
        return value
    raise _wrong(key, value, _type_name(tp))


def load_section(cls: type[T], data: Mapping[str, Any], prefix: str) -> T:
    """Build dataclass ``cls`` from TOML table ``data``; ``prefix`` names the table in errors.

    Missing keys take the field defaults; unknown keys, wrong types and values that the
    declared bounds or the section's own checks reject become :class:`ConfigError`.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"[{prefix}] must be a table, got {data!r}")
    fields = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]  # cls: a dataclass
    unknown = sorted(set(data) - fields)
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(f'{prefix}.{k}' for k in unknown)}; "
            f"allowed keys in [{prefix}]: {', '.join(sorted(fields))}"
        )
    hints = typing.get_type_hints(cls)
    kwargs = {name: _coerce(value, hints[name], f"{prefix}.{name}") for name, value in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"[{prefix}] {exc}") from None


def section_to_dict(obj: Any) -> Any:
    """Plain JSON-able form of a settings dataclass (for log metadata and hashing)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: section_to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (list, tuple)):
        return [section_to_dict(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, Mapping):
        return {k: section_to_dict(v) for k, v in obj.items()}
    return obj
