"""Plug-ins: the one lookup of controllers and drivers (built-in or installed).

A controller or a driver is found by name in one :class:`Registry` per kind, in this order:

1. tankd's own (``ADP-2``, ``fmu``, ...: :data:`daemon.control.registry.CONTROLLERS`,
   :data:`drivers.registry.DRIVERS`);
2. the entry points of installed distributions, in group ``tankd.controllers`` (object: a
   factory ``make(name, table, params) -> Controller``) or ``tankd.drivers`` (``make(table,
   params) -> Driver``), found with :func:`importlib.metadata.entry_points`;
3. for controllers, a factory given as ``pkg.module:attr`` that is not installed as an entry
   point (``--controller mylab.pi:make``).

Each of the three becomes an :class:`importlib.metadata.EntryPoint` and is loaded the same
way. What goes wrong with a plug-in (it cannot be imported, its factory raises, or returns
something that is not a ``Controller``/``Driver``) is a :class:`PluginError`, a
:class:`~daemon.config.ConfigError` (exit 2) that names the entry point and its target. Built-in
factories are called as they are, so their own errors read as before.

The registry sets the built object's ``name`` to the name it was asked for: the log records
that name with every step, and ``replay --verify`` rebuilds the controller from it.
"""

from __future__ import annotations

import importlib.metadata as md
import inspect
import re
import sys
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Generic, TypeGuard, TypeVar

from daemon.config import ConfigError

__all__ = ["PluginError", "Plugin", "Registry"]

T = TypeVar("T")

#: a factory given directly: ``package.module:attribute`` (the attribute may be dotted)
SPEC = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")


class PluginError(ConfigError):
    """A plug-in that cannot be used; the message names it, its entry point's target and the fix."""


@dataclass(frozen=True)
class Plugin:
    """Where a name comes from.

    Attributes:
        name: the name in configuration (``controller.name``, ``service.plant``).
        target: the factory, ``module:attr``.
        origin: ``"built-in"``, ``"entry point"`` or ``"module:attr"`` (given directly).
        distribution, version: the distribution that declares the entry point (for a built-in:
            tankd), None for a factory given directly.
        problem: why the entry point is not used although it is installed (a name that a
            built-in or another distribution already has), else None.
    """

    name: str
    target: str
    origin: str
    distribution: str | None = None
    version: str | None = None
    problem: str | None = None

    def describe(self) -> str:
        """``'lab-pi' (entry point tankd_lab.pi:make of tankd-lab 0.1.0)``, for messages."""
        where = f"{self.origin} {self.target}"
        if self.origin == "entry point" and self.distribution:
            where += f" of {self.distribution} {self.version}"
        return f"{self.name!r} ({where})"

    def fix(self) -> str:
        """What to do about a plug-in that fails."""
        if self.origin == "entry point" and self.distribution:
            return (
                f"fix the distribution {self.distribution}, or remove it with pip uninstall "
                f"{self.distribution}"
            )
        return f"check that {self.target.split(':')[0]} is importable and defines the factory"


def _tankd_version() -> str:
    from daemon import __version__

    return __version__


class Registry(Generic[T]):
    """The controllers (or drivers) of one kind: built-in names, entry points, ``module:attr``.

    ``builtins`` maps a name to the module whose ``make`` builds it; ``base`` is the class every
    built object must be an instance of; ``signature`` the factory's, for messages;
    ``passes_name``: the factory takes the name first (controllers); ``key`` the configuration
    key that names one (``controller.name``); ``specs``: ``module:attr`` is accepted. The
    installed entry points are read once per process (:meth:`refresh` reads them again).
    """

    def __init__(
        self,
        kind: str,
        group: str,
        builtins: Mapping[str, str],
        base: type,
        signature: str,
        key: str,
        *,
        passes_name: bool,
        specs: bool,
    ) -> None:
        self.kind, self.group, self.builtins, self.base = kind, group, builtins, base
        self.signature, self.key = signature, key
        self.passes_name, self.specs = passes_name, specs
        self._found: dict[str, tuple[Plugin, md.EntryPoint]] | None = None

    # -- discovery ---------------------------------------------------------------------------

    def refresh(self) -> None:
        """Forget the entry points read so far (a distribution installed since)."""
        self._found = None

    def _discover(self) -> dict[str, tuple[Plugin, md.EntryPoint]]:
        """Every installed entry point of the group by name, the first of a name kept; names
        that clash are kept with their ``problem``, under ``name@distribution``."""
        if self._found is not None:
            return self._found
        found: dict[str, tuple[Plugin, md.EntryPoint]] = {}
        for ep in md.entry_points(group=self.group):
            dist = ep.dist
            dist_name = dist.metadata["Name"] if dist is not None else None
            version = dist.version if dist is not None else None
            plugin = Plugin(ep.name, ep.value, "entry point", dist_name, version)
            first = found.get(ep.name)
            if first is not None and first[0].target == ep.value:
                continue  # the same distribution seen twice on the path
            problem = None
            if ep.name in self.builtins:
                problem = f"the name is tankd's built-in {self.kind}'s; rename the entry point"
            elif first is not None:
                problem = (
                    f"the name is already given by {first[0].distribution} ({first[0].target}); "
                    "uninstall one of the two"
                )
            if problem is None:
                found[ep.name] = (plugin, ep)
            else:
                clash = Plugin(ep.name, ep.value, "entry point", dist_name, version, problem)
                found[f"{ep.name}@{dist_name}"] = (clash, ep)
        self._found = found
        return found

    def installed(self) -> list[Plugin]:
        """The installed entry points of the group (those not used with their ``problem``)."""
        return [plugin for plugin, _ in self._discover().values()]

    def names(self) -> list[str]:
        """The names that can be asked for: the built-ins, then the usable installed ones."""
        return [*self.builtins, *(p.name for p in self.installed() if p.problem is None)]

    def knows(self, name: object) -> TypeGuard[str]:
        """Whether ``name`` is a built-in, an installed entry point or (if allowed) a
        ``module:attr`` spec; whether it loads is another matter (:meth:`build` says)."""
        if not isinstance(name, str):
            return False
        return name in self.names() or (self.specs and SPEC.match(name) is not None)

    def __contains__(self, name: object) -> bool:
        return self.knows(name)

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self.names())

    def table_keys(self) -> set[str]:
        """The sub-table names ``[<key>.<name>]`` that belong to some controller: the built-in
        modules' own and every installed plug-in's name."""
        return {m.rsplit(".", 1)[-1] for m in self.builtins.values()} | set(self.names())

    def choices(self) -> str:
        """The names for messages and ``--help``: built-ins, installed (with their origin)."""
        text = ", ".join(self.builtins)
        installed = [p for p in self.installed() if p.problem is None]
        if installed:
            text += "; installed: " + ", ".join(
                f"{p.name} ({p.distribution} {p.version})" for p in installed
            )
        if self.specs:
            text += "; or a factory as package.module:attr"
        return text

    # -- lookup ------------------------------------------------------------------------------

    def plugin(self, name: str) -> tuple[Plugin, md.EntryPoint]:
        """Where ``name`` comes from and its entry point; :class:`ConfigError` for an unknown
        name, listing the choices."""
        if name in self.builtins:
            target = f"{self.builtins[name]}:make"
            plugin = Plugin(name, target, "built-in", "tankd", _tankd_version())
            return plugin, md.EntryPoint(name, target, self.group)
        found = self._discover().get(name)
        if found is not None and found[0].problem is None:
            return found
        if self.specs and SPEC.match(name):
            return Plugin(name, name, "module:attr"), md.EntryPoint(name, name, self.group)
        raise ConfigError(f"{self.key} = {name!r} is not allowed: choose one of {self.choices()}")

    def load(self, name: str) -> tuple[Plugin, Callable[..., Any]]:
        """The factory of ``name``; :class:`PluginError` if it cannot be imported or called."""
        plugin, ep = self.plugin(name)
        if plugin.origin == "built-in":
            return plugin, ep.load()
        try:
            factory = ep.load()
        except Exception as exc:  # whatever an import raises: the plug-in's, not ours
            raise PluginError(
                f"{self.kind} plug-in {plugin.describe()} cannot be imported: "
                f"{type(exc).__name__}: {exc}; {plugin.fix()}"
            ) from None
        if not callable(factory):
            raise PluginError(
                f"{self.kind} plug-in {plugin.describe()} is a {type(factory).__name__}, not a "
                f"factory {self.signature}; point the entry point at the factory"
            )
        try:
            inspect.signature(factory).bind(*range(3 if self.passes_name else 2))
        except TypeError:
            raise PluginError(
                f"{self.kind} plug-in {plugin.describe()} cannot be called as {self.signature}: "
                f"its signature is {factory.__name__}{inspect.signature(factory)}"
            ) from None
        except ValueError:
            pass  # no signature to inspect (a builtin): the call will tell
        return plugin, factory

    def build(self, name: str, *args: Any) -> T:
        """``name``'s factory called with ``args`` (and the name first, for controllers); its
        product checked and named ``name``."""
        plugin, factory = self.load(name)
        call_args = (name, *args) if self.passes_name else args
        if plugin.origin == "built-in":
            return self._named(factory(*call_args), name)
        try:
            built = factory(*call_args)
        except ConfigError as exc:
            raise PluginError(f"{self.kind} plug-in {plugin.describe()}: {exc}") from None
        except Exception as exc:  # the plug-in's own failure, named, never a traceback
            raise PluginError(
                f"{self.kind} plug-in {plugin.describe()} raised while being built: "
                f"{type(exc).__name__}: {exc}; {plugin.fix()}"
            ) from None
        if not isinstance(built, self.base):
            raise PluginError(
                f"{self.kind} plug-in {plugin.describe()} returned a {type(built).__name__}, "
                f"not a {self.base.__module__}.{self.base.__name__}; its factory {self.signature} "
                "must return one"
            )
        return self._named(built, name)

    def _named(self, built: Any, name: str) -> T:
        """``built`` (checked to be a ``base`` by the caller) known by ``name``."""
        if getattr(built, "name", None) != name:
            try:
                built.name = name
            except AttributeError:
                raise PluginError(
                    f"{self.kind} {name!r}: its name attribute cannot be set to the name it is "
                    "configured under; make name a plain attribute"
                ) from None
        return built

    # -- listing -----------------------------------------------------------------------------

    def listing(self) -> list[dict[str, Any]]:
        """Every built-in and installed entry, each loaded to tell ``ok`` from ``broken``."""
        rows = [self._row(self.plugin(name)[0], name) for name in self.builtins]
        for key, (plugin, _) in self._discover().items():
            rows.append(self._row(plugin, key))
        return rows

    def _row(self, plugin: Plugin, key: str) -> dict[str, Any]:
        row: dict[str, Any] = {
            "name": plugin.name,
            "origin": plugin.origin,
            "target": plugin.target,
            "distribution": plugin.distribution,
            "version": plugin.version,
            "group": self.group,
            "status": "ok",
        }
        error = plugin.problem
        if error is None:
            try:
                _, factory = self.load(key)
                row["module_file"] = getattr(sys.modules.get(factory.__module__), "__file__", None)
            except ConfigError as exc:
                error = str(exc)
        if error is not None:
            row.update(status="broken", error=error)
        return row
