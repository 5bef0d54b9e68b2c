"""Configuration: typed dataclass sections loaded from TOML with clear errors.

Every section is a frozen dataclass whose fields carry their defaults. :func:`load_section`
turns a TOML table into such a dataclass, rejecting unknown keys, wrong types and
out-of-range values with a :class:`ConfigError` that names the key, the value and what is
allowed. Modules define their own sections (``LoopSettings``, ``AdpSettings``, ...) and
checks in ``__post_init__``; this module only holds the shared machinery.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

__all__ = ["ConfigError", "load_section", "read_toml", "check", "section_to_dict"]


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names key, value and fix."""


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file, turning I/O and syntax problems into :class:`ConfigError`."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(
            f"configuration file {str(path)!r} does not exist; give an existing file with --config"
        ) from None
    except IsADirectoryError:
        raise ConfigError(
            f"configuration file {str(path)!r} is a directory; give a TOML file with --config"
        ) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"configuration file {str(path)!r} is not a text file (byte {exc.start} is not UTF-8); "
            "give a TOML file with --config"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"configuration file {str(path)!r} is not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(
            f"configuration file {str(path)!r} cannot be read ({exc.strerror or exc}); "
            "give a readable TOML file with --config"
        ) from None


def check(condition: bool, key: str, value: Any, allowed: str) -> None:
    """Raise :class:`ConfigError` for ``key`` unless ``condition`` holds."""
    if not condition:
        raise ConfigError(f"{key} = {value!r} is not allowed: {allowed}")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(
            f"{key} = {value!r} has the wrong type: expected {' or '.join(_type_name(a) for a in args)}"
        )
    if origin is typing.Literal:
        if value in args:
            return value
        raise ConfigError(
            f"{key} = {value!r} is not allowed: choose one of {', '.join(repr(a) for a in args)}"
        )
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            raise ConfigError(
                f"{key} = {value!r} is not allowed: choose one of {', '.join(repr(m.value) for m in tp)}"
            ) from None
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} = {value!r} has the wrong type: expected a list")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(
                    f"{key} = {value!r} needs exactly {len(args)} values, got {len(value)}"
                )
            return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        items = [_coerce(v, inner, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if isinstance(tp, type) and hasattr(tp, "from_table"):
        # a section whose keys are open-ended (e.g. any plant parameter) parses itself
        return tp.from_table(value, key)
    if origin is Mapping:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} = {value!r} has the wrong type: expected a table")
        return (
            {k: _coerce(v, args[1], f"{key}.{k}") for k, v in value.items()}
            if args
            else dict(value)
        )
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} = {value!r} has the wrong type: expected a table")
        return load_section(tp, value, key)
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} = {value!r} has the wrong type: expected a number")
        if not math.isfinite(value):
            raise ConfigError(f"{key} = {value!r} is not allowed: the number must be finite")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} = {value!r} has the wrong type: expected a whole number")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r} has the wrong type: expected true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r} has the wrong type: expected a string")
        return value
    if tp is Path:
        if not isinstance(value, (str, Path)):
            raise ConfigError(f"{key} = {value!r} has the wrong type: expected a path string")
        return Path(value)
    if isinstance(value, tp):
        return value
    raise ConfigError(f"{key} = {value!r} has the wrong type: expected {_type_name(tp)}")


def load_section(cls: type[T], data: Mapping[str, Any], prefix: str) -> T:
    """Build dataclass ``cls`` from TOML table ``data``; ``prefix`` names the table in errors.

    Missing keys take the field defaults; unknown keys, wrong types and values that the
    dataclass's own ``__post_init__`` rejects (``ValueError``) become :class:`ConfigError`.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"[{prefix}] must be a table, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(f'{prefix}.{k}' for k in unknown)}; allowed keys in [{prefix}]: "
            f"{', '.join(sorted(fields))}"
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
