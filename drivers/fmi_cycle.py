"""One C call per Co-Simulation cycle: ``tankd_cs_cycle`` of ``drivers/fmi_cycle.c``.

A cycle of the FMU driver makes three or four FMI calls (set the input, step, read the
levels and the overflow flag). Through ctypes each costs its own argument conversion and
status check in Python; the small C library built here makes them all in one call, on
the FMU's own function pointers, and converts the units of the mapping in C as the
Python side does (the same operations in the same order, so the same bits).

The library is compiled with the project's C compiler and flags (those of the plant FMU,
:mod:`plant_fmu.build`) into the FMU's output folder (:func:`plant_fmu.build.fmu_output_dir`),
under a name holding the hash of its source, the FMI headers, the compiler and the flags:
a changed source gets a new file, and a file that exists is whole (it is renamed into place
once compiled). It is built first as the extension module ``tankd_cycle`` (with Python's
headers), whose ``cycle`` is called as any built-in function; where that cannot be built,
as the plain library, called through ctypes with a one-line warning (slower: ctypes
converts each argument through its type's converter and builds the C call at every call).
:func:`load_cycle` returns None with a one-line warning when neither can be built or
loaded; the driver then makes the calls one by one.
"""

from __future__ import annotations

import ctypes
import enum
import functools
import hashlib
import importlib.machinery
import importlib.util
import logging
import os
import subprocess
import sys
import sysconfig
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import fmpy
import numpy as np
from fmpy.model_description import ScalarVariable
from numpy.typing import NDArray

from drivers.fmi import Fmi2, FmiError, Refs
from plant_fmu.build import CFLAGS, BuildError, find_compiler, fmu_output_dir

__all__ = [
    "CycleBuffers",
    "CsCycle",
    "CycleStruct",
    "Failed",
    "FlagKind",
    "flag_kind",
    "load_cycle",
    "load_ctypes_cycle",
    "build_cycle",
]

log = logging.getLogger(__name__)

SOURCE = Path(__file__).resolve().parent / "fmi_cycle.c"
#: the FMI headers the source includes (fmpy ships the standard's)
_HEADERS = ("fmi2FunctionTypes.h", "fmi2TypesPlatform.h")


class Failed(enum.IntEnum):
    """Which call of a cycle failed (``failed`` of the struct, as ``fmi_cycle.c`` numbers them)."""

    NONE = 0
    SET_REAL = 1
    DO_STEP = 2
    GET_REAL = 3
    GET_FLAG = 4


class CycleStruct(ctypes.Structure):
    """``tankd_cycle`` of ``fmi_cycle.c``: what one cycle calls, filled once at open."""

    _fields_ = [
        ("set_real", ctypes.c_void_p),
        ("do_step", ctypes.c_void_p),
        ("get_real", ctypes.c_void_p),
        ("get_boolean", ctypes.c_void_p),
        ("get_integer", ctypes.c_void_p),
        ("component", ctypes.c_void_p),
        ("in_ref", ctypes.c_uint),
        ("in_unit", ctypes.c_int),
        ("in_scale", ctypes.c_double),
        ("in_offset", ctypes.c_double),
        ("out_refs", ctypes.POINTER(ctypes.c_uint)),
        ("n_out", ctypes.c_size_t),
        ("out_raw", ctypes.POINTER(ctypes.c_double)),
        ("unit", ctypes.c_int),
        ("scale", ctypes.POINTER(ctypes.c_double)),
        ("offset", ctypes.POINTER(ctypes.c_double)),
        ("levels", ctypes.POINTER(ctypes.c_double)),
        ("flag_kind", ctypes.c_int),
        ("flag_ref", ctypes.c_uint),
        ("flag", ctypes.POINTER(ctypes.c_int)),
        ("failed", ctypes.c_int),
    ]


def _headers_dir() -> Path:
    return Path(fmpy.__file__).resolve().parent / "c-code"


def _key(cc: list[str], extra: list[str]) -> str:
    """Hash of the source, the FMI headers, the compiler (and its version), the flags and, for
    the extension module, the Python it is built for."""
    digest = hashlib.sha256(SOURCE.read_bytes())
    for name in _HEADERS:
        digest.update((_headers_dir() / name).read_bytes())
    version = subprocess.run([*cc, "--version"], capture_output=True, text=True, check=False)
    digest.update("\0".join([*cc, version.stdout, *CFLAGS, *extra]).encode())
    if extra:
        digest.update(f"{sys.version}\0{sysconfig.get_config_var('EXT_SUFFIX')}".encode())
    return digest.hexdigest()[:16]


#: the extension module's name (its init function is ``PyInit_tankd_cycle``)
MODULE = "tankd_cycle"


def _python_flags() -> list[str]:
    """The flags that make the source the extension module: its macro and Python's headers."""
    include = Path(sysconfig.get_paths()["include"])
    if not (include / "Python.h").is_file():
        raise BuildError(
            f"Python.h is not in {include}: install this Python's development headers "
            "(python3-dev, say)"
        )
    return ["-DTANKD_PYTHON", "-I", str(include)]


def build_cycle(extension: bool = False) -> Path:
    """The compiled library (built now if this source, compiler and flags have none yet); with
    ``extension``, the extension module ``tankd_cycle`` for this Python.

    Raises :class:`plant_fmu.build.BuildError` without a C compiler (or Python's headers, for
    the extension) or when it fails.
    """
    cc = find_compiler()
    extra = _python_flags() if extension else []
    out = fmu_output_dir()
    lib = out / f"{MODULE}{'_py' if extension else ''}-{_key(cc, extra)}.so"
    if lib.is_file():
        return lib
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".build-", dir=out) as tmp:
        staged = Path(tmp) / lib.name
        cmd = [*cc, *CFLAGS, *extra, "-I", str(_headers_dir()), "-o", str(staged), str(SOURCE)]
        result = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if result.returncode != 0:
            raise BuildError(
                f"compiling {SOURCE.name} with {cc[0]} failed (exit status {result.returncode})"
                f"{': ' if result.stderr.strip() else ''}{result.stderr.strip()}"
            )
        os.replace(staged, lib)
    return lib


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _extension_cycle() -> Any:
    """``cycle`` of the extension module, built (if need be) and loaded; raises
    :class:`plant_fmu.build.BuildError`, ``OSError`` or ``ImportError`` when it cannot be."""
    lib = build_cycle(extension=True)
    loader = importlib.machinery.ExtensionFileLoader(MODULE, str(lib))
    spec = importlib.util.spec_from_file_location(MODULE, lib, loader=loader)
    if spec is None:
        raise ImportError(f"no module spec for {lib}")
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module.cycle


def _ctypes_cycle() -> Any:
    """``tankd_cs_cycle`` of the plain library through ctypes; raises
    :class:`plant_fmu.build.BuildError` or ``OSError`` when it cannot be built or loaded."""
    # PyDLL: the call keeps the interpreter lock. A CDLL call releases and takes it back
    # around the cycle, which costs a little more even alone and lets a waiting thread
    # (the log's writer) in, the loop then waiting for it (see drivers.fmi)
    fn = ctypes.PyDLL(str(build_cycle())).tankd_cs_cycle
    fn.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_double]
    fn.restype = ctypes.c_int
    return fn


@functools.cache
def _load(cc: str) -> Any:
    """The cycle built with the compiler of ``$CC`` = ``cc``: the extension module's, else the
    ctypes one, else None (cached: one build, load and warning per process and compiler)."""
    try:
        return _extension_cycle()
    except (BuildError, OSError, ImportError) as exc:
        why = _one_line(exc)
    fn = load_ctypes_cycle()
    if fn is not None:
        log.warning("the FMU cycle's C call goes through ctypes (slower): %s", why)
    return fn


@functools.cache
def _load_ctypes(cc: str) -> Any:
    """:func:`_ctypes_cycle` built with the compiler of ``$CC`` = ``cc``, or None (cached)."""
    try:
        return _ctypes_cycle()
    except (BuildError, OSError) as exc:
        log.warning(
            "the FMU cycle runs as separate FMI calls (slower; driver.fmu.c_cycle = false "
            "chooses them without this warning): %s",
            _one_line(exc),
        )
        return None


def load_cycle() -> Any:
    """The one-call cycle ``cycle(address, u, t, h) -> status``: the extension module's, or
    ``tankd_cs_cycle`` through ctypes (with a one-line warning, once), or None (with a
    one-line warning, once) if neither can be built or loaded."""
    return _load(os.environ.get("CC", ""))


def load_ctypes_cycle() -> Any:
    """``tankd_cs_cycle(cycle, u, t, h)`` as a ctypes function, or None (with a one-line
    warning, once) if the library cannot be built or loaded: the fallback of
    :func:`load_cycle`, the same call."""
    return _load_ctypes(os.environ.get("CC", ""))


class FlagKind(enum.IntEnum):
    """How the overflow flag arrives (``flag_kind`` of the struct)."""

    NONE = 0
    BOOLEAN = 1  # one more call
    INTEGER = 2  # one more call
    REAL = 3  # with the levels, the fourth value of the same call

    @property
    def called(self) -> bool:
        """Whether the flag is read by a call of its own."""
        return self in (FlagKind.BOOLEAN, FlagKind.INTEGER)


#: the kind of each FMI type a flag may have
_FLAG_KINDS = {
    "Real": FlagKind.REAL,
    "Boolean": FlagKind.BOOLEAN,
    "Integer": FlagKind.INTEGER,
    "Enumeration": FlagKind.INTEGER,
}


def flag_kind(flag: ScalarVariable | None) -> FlagKind:
    """How the overflow flag ``flag`` is read (None: there is none)."""
    if flag is None:
        return FlagKind.NONE
    kind = _FLAG_KINDS.get(flag.type)
    if kind is None:  # an FMU's own ``overflow`` is taken without the mapping's type check
        raise ValueError(f"{flag.name} is of type {flag.type}: a flag is Boolean, Integer or Real")
    return kind


@dataclass
class CycleBuffers:
    """The references, conversions and buffers of one FMU's cycle, made once at open.

    Both ways of making the cycle use them: the one C call (:class:`CsCycle`) and the
    driver's separate calls. ``raw`` takes what ``fmi2GetReal`` of ``out_refs`` gives (the levels,
    then a Real flag); ``levels`` the levels in tankd's units, ``raw * scale + offset``
    (``raw`` itself where ``unit``); ``flag[0]`` is 1 while the overflow flag is true.
    """

    in_ref: int
    in_scale: float
    in_offset: float
    out_refs: Refs
    scale: NDArray[np.float64]
    offset: NDArray[np.float64]
    flag_kind: FlagKind
    flag_ref: int = 0
    levels: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    flag: Any = field(default_factory=lambda: (ctypes.c_int * 1)())
    #: the Boolean or Integer flag's reader for :meth:`fetch` (``Fmi2.flag_reader``)
    reader: Callable[[], bool] | None = None
    raw: NDArray[np.float64] = field(init=False)
    raw_out: Any = field(init=False)  # a C pointer to ``raw``
    unit: bool = field(init=False)
    in_unit: bool = field(init=False)

    def __post_init__(self) -> None:
        self.raw = np.zeros(self.out_refs.n.value)
        self.raw_out = _doubles(self.raw)
        self.unit = bool(np.all(self.scale == 1.0) and not np.any(self.offset))
        self.in_unit = self.in_scale == 1.0 and not self.in_offset

    def fetch(self, fmi: Fmi2) -> None:
        """Read the levels and the flag by separate FMI calls (what ``tankd_cs_cycle`` does in
        C after its step); a failed call raises :class:`~drivers.fmi.FmiError`."""
        fmi.get_real(self.out_refs, self.raw_out)
        raw3 = self.raw[:3]
        if self.unit:
            self.levels[:] = raw3
        else:
            np.multiply(raw3, self.scale, out=self.levels)
            self.levels += self.offset
        if self.reader is not None:
            self.flag[0] = self.reader()
        else:
            self.flag[0] = self.flag_kind is FlagKind.REAL and bool(self.raw[3] != 0.0)


def _doubles(a: NDArray[np.float64]) -> Any:
    """A C pointer to the data of a contiguous float64 array (which must outlive it)."""
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


#: the FMI function of each failed call
_FUNCTION = {
    Failed.SET_REAL: "fmi2SetReal",
    Failed.DO_STEP: "fmi2DoStep",
    Failed.GET_REAL: "fmi2GetReal",
}


class CsCycle:
    """One FMU instance's cycle through ``tankd_cs_cycle``: the struct, filled once.

    ``call(arg, u, t, h)`` makes the cycle (``arg`` is the struct's address) and returns the
    status; :meth:`error` turns a failed one into the :class:`~drivers.fmi.FmiError` naming
    the call. The struct points into ``buffers``: this object keeps them alive.
    """

    def __init__(self, fn: Any, fmi: Fmi2, buffers: CycleBuffers) -> None:
        self.call = fn
        self._fmi = fmi
        self._buffers = buffers  # the struct points into them
        s = CycleStruct()
        for member, name in (
            ("set_real", "fmi2SetReal"),
            ("do_step", "fmi2DoStep"),
            ("get_real", "fmi2GetReal"),
            ("get_boolean", "fmi2GetBoolean"),
            ("get_integer", "fmi2GetInteger"),
        ):
            setattr(s, member, fmi.address(name))
        s.component = fmi.component
        b = buffers
        s.in_ref, s.in_unit = b.in_ref, int(b.in_unit)
        s.in_scale, s.in_offset = b.in_scale, b.in_offset
        s.out_refs, s.n_out = b.out_refs.vr, b.out_refs.n
        s.out_raw = _doubles(b.raw)
        s.unit = int(b.unit)
        s.scale, s.offset, s.levels = _doubles(b.scale), _doubles(b.offset), _doubles(b.levels)
        s.flag_kind, s.flag_ref = b.flag_kind, b.flag_ref
        s.flag = ctypes.cast(b.flag, ctypes.POINTER(ctypes.c_int))
        self._flag_function = f"fmi2Get{b.flag_kind.name.title()}"
        self._struct = s
        self.arg = ctypes.addressof(s)

    @property
    def failed(self) -> Failed:
        """Which call of the last cycle failed."""
        return Failed(self._struct.failed)

    def error(self, status: int) -> FmiError:
        """The exception for the failed call of the last cycle (``status`` its result)."""
        return self._fmi.error(_FUNCTION.get(self.failed, self._flag_function), status)

    def failure(self, status: int) -> FmiError:
        """A failed cycle (``status`` its result): raised at once if the input or the step
        failed; else the plant advanced but its levels could not be read, and the error is
        returned for the next ``read`` to raise."""
        error = self.error(status)
        if self.failed in (Failed.SET_REAL, Failed.DO_STEP):
            raise error
        return error
