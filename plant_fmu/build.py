"""Build the three-tank plant FMU from the C sources in this package.

``python -m plant_fmu.build`` compiles ``src/*.c`` with the C compiler (``$CC``, else
``gcc``, else ``cc``) into one shared library that serves both FMI 2.0 Co-Simulation and
Model Exchange, zips it with ``modelDescription.xml`` and the sources into
``ThreeTank.fmu`` and prints the absolute path of that file as its last line.

The FMU is rebuilt only when it is missing or stale: a build key (hash of the sources,
the model description, the FMI headers, the compiler and its flags) is stored beside
it. :func:`build_fmu` builds any FMU described by an :class:`FmuSource` the same way
(the tests and benchmarks build a second, foreign FMU with it: :func:`foreign_source`).
The output goes to ``$TANKD_FMU_DIR`` if set, else to ``plant_fmu/out/`` when the
package directory is writable, else to ``$XDG_CACHE_HOME/tankd`` (default
``~/.cache/tankd``). Concurrent builds are serialised by a file lock and each file is
replaced atomically, so a reader never sees a half-written FMU.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "BuildError",
    "MODEL_IDENTIFIER",
    "CFLAGS",
    "FmuSource",
    "project_source",
    "foreign_source",
    "build_fmu",
    "ensure_built",
    "fmu_output_dir",
    "find_compiler",
    "main",
]

MODEL_IDENTIFIER = "ThreeTank"
PACKAGE_DIR = Path(__file__).resolve().parent
SRC_DIR = PACKAGE_DIR / "src"
MODEL_DESCRIPTION = PACKAGE_DIR / "modelDescription.xml"
C_SOURCES = ("model.c", "fmi2Functions.c")
HEADERS = ("config.h", "model.h")
# -ffp-contract=off: no fused multiply-add, so that a Co-Simulation step rounds exactly
# like daemon.model.step; -fvisibility=hidden: export only the fmi2 functions.
CFLAGS = (
    "-std=c11",
    "-O2",
    "-fPIC",
    "-shared",
    "-fvisibility=hidden",
    "-ffp-contract=off",
    "-Wall",
    "-Wextra",
    "-Werror",
)
LIBS = ("-lm",)


class BuildError(RuntimeError):
    """The FMU cannot be built (no compiler, compiler error, unsupported platform)."""


@dataclass(frozen=True)
class FmuSource:
    """What one FMU is built from: C sources and headers in ``src_dir`` and a model description.

    ``name`` is the file's stem (``NAME.fmu``; default the model identifier), so that two
    FMUs of one binary (e.g. with and without Co-Simulation) can share a folder.
    """

    model_identifier: str
    src_dir: Path
    model_description: Path
    c_sources: tuple[str, ...]
    headers: tuple[str, ...]
    name: str = ""

    @property
    def stem(self) -> str:
        return self.name or self.model_identifier


def project_source() -> FmuSource:
    """The project's plant FMU (read at call time, so a patched ``SRC_DIR`` or description
    counts)."""
    return FmuSource(MODEL_IDENTIFIER, SRC_DIR, MODEL_DESCRIPTION, C_SOURCES, HEADERS)


#: a second FMU of the same three tanks with its own names, units and integrator (``foreign/``)
FOREIGN_DIR = PACKAGE_DIR / "foreign"


def foreign_source(me_only: bool = False) -> FmuSource:
    """The foreign FMU ``TankRig``: levels in cm, input as a 0-100 % duty, a tunable ``gain``.

    With ``me_only`` its model description offers Model Exchange only (file ``TankRigME.fmu``).
    """
    md = FOREIGN_DIR / ("modelDescriptionME.xml" if me_only else "modelDescription.xml")
    return FmuSource(
        "TankRig", FOREIGN_DIR, md, ("tankrig.c",), (), name="TankRigME" if me_only else ""
    )


def find_compiler() -> list[str]:
    """The C compiler command: ``$CC`` if set, else ``gcc``, else ``cc``."""
    env = os.environ.get("CC", "").strip()
    if env:
        cmd = shlex.split(env)
        if shutil.which(cmd[0]) is None:
            raise BuildError(
                f"the C compiler CC={env!r} was not found; set CC to an installed C compiler or "
                "unset it"
            )
        return cmd
    for name in ("gcc", "cc"):
        path = shutil.which(name)
        if path is not None:
            return [path]
    raise BuildError(
        "no C compiler found (looked for $CC, gcc and cc): the plant FMU is built from C source. "
        "Install one, e.g. `apt-get install gcc` (Debian/Ubuntu) or `dnf install gcc` (Fedora), "
        "or set CC to the compiler's command."
    )


def _fmi_headers_dir() -> Path:
    import fmpy

    path = Path(fmpy.__file__).resolve().parent / "c-code"
    if not (path / "fmi2Functions.h").is_file():
        raise BuildError(
            f"the FMI 2.0 headers are missing from fmpy (expected {path}/fmi2Functions.h); "
            "reinstall fmpy"
        )
    return path


def _binary_platform() -> str:
    if platform.system() != "Linux" or sys.maxsize <= 2**32:
        raise BuildError(
            "the plant FMU is built for 64-bit Linux (binaries/linux64) only, not "
            f"{platform.system()}"
        )
    return "linux64"


def fmu_output_dir() -> Path:
    """Where the FMU goes: ``$TANKD_FMU_DIR``, else ``plant_fmu/out/`` if writable, else the user
    cache."""
    override = os.environ.get("TANKD_FMU_DIR", "").strip()
    if override:
        return Path(override).expanduser().resolve()
    local = PACKAGE_DIR / "out"
    if os.access(local if local.exists() else PACKAGE_DIR, os.W_OK):
        return local
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(cache) / "tankd"


def _build_key(cc: list[str], source: FmuSource) -> str:
    """Hash of everything the FMU is made from; a different key means a stale FMU."""
    digest = hashlib.sha256()

    def add(label: str, data: bytes) -> None:
        digest.update(f"{label}\0{len(data)}\0".encode())
        digest.update(data)

    for name in (*source.c_sources, *source.headers):
        add(name, (source.src_dir / name).read_bytes())
    add("modelDescription.xml", source.model_description.read_bytes())
    headers = _fmi_headers_dir()
    for header in sorted(headers.glob("fmi2*.h")):
        add(header.name, header.read_bytes())
    version = subprocess.run([*cc, "--version"], capture_output=True, text=True, check=False).stdout
    add("compiler", "\0".join([*cc, version, *CFLAGS, *LIBS]).encode())
    return digest.hexdigest()


def _check_guid(source: FmuSource) -> None:
    """The binary refuses a model description with another GUID: catch that at build time."""
    texts = [(source.src_dir / n).read_text() for n in (*source.headers, *source.c_sources)]
    tokens = [
        m.group(1)
        for t in texts
        for m in re.finditer(r'#define\s+INSTANTIATION_TOKEN\s+"([^"]+)"', t)
    ]
    guid = re.search(r'\bguid="([^"]+)"', source.model_description.read_text())
    if len(tokens) != 1 or guid is None or tokens[0] != guid.group(1):
        raise BuildError(
            f"the guid of {source.model_description.name} differs from INSTANTIATION_TOKEN in "
            f"the sources of {source.src_dir}"
        )


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    with open(path, "a+b") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _compile_and_zip(cc: list[str], source: FmuSource, target: Path) -> None:
    binary = f"binaries/{_binary_platform()}/{source.model_identifier}.so"
    with tempfile.TemporaryDirectory(prefix=".build-", dir=target.parent) as tmp:
        lib = Path(tmp) / f"{source.model_identifier}.so"
        cmd = [
            *cc,
            *CFLAGS,
            "-I",
            str(source.src_dir),
            "-I",
            str(_fmi_headers_dir()),
            "-o",
            str(lib),
        ]
        cmd += [str(source.src_dir / name) for name in source.c_sources] + list(LIBS)
        result = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if result.returncode != 0:
            raise BuildError(
                f"compiling the FMU {source.stem} failed:\n$ "
                f"{shlex.join(cmd)}\n{result.stderr.strip()}"
            )
        staged = Path(tmp) / target.name
        with zipfile.ZipFile(staged, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.write(source.model_description, "modelDescription.xml")
            zf.write(lib, binary)
            for name in (*source.c_sources, *source.headers):
                zf.write(source.src_dir / name, f"sources/{name}")
        os.replace(staged, target)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def ensure_built(force: bool = False) -> Path:
    """Build the FMU if it is missing or stale (or always, with ``force``) and return its path.

    Args:
        force: rebuild even if the existing FMU is up to date.

    Returns:
        The absolute path of ``ThreeTank.fmu``.

    Raises:
        BuildError: no C compiler, the compiler failed, or the platform is not 64-bit Linux.
    """
    return build_fmu(project_source(), fmu_output_dir(), force)


def build_fmu(source: FmuSource, out: Path, force: bool = False) -> Path:
    """Build ``source`` into ``out/STEM.fmu`` if it is missing or stale (or always, with ``force``).

    The same checks, flags, build key, lock and atomic replacement as :func:`ensure_built`.
    Returns the absolute path of the FMU; raises :class:`BuildError` as :func:`ensure_built` does.
    """
    _check_guid(source)
    cc = find_compiler()
    key = _build_key(cc, source)
    out.mkdir(parents=True, exist_ok=True)
    fmu = out / f"{source.stem}.fmu"
    stamp = out / f"{source.stem}.fmu.key"
    with _locked(out / f".{source.stem}.lock"):
        fresh = fmu.is_file() and stamp.is_file() and stamp.read_text().strip() == key
        if force or not fresh:
            _compile_and_zip(cc, source, fmu)
            _write_atomic(stamp, key + "\n")
    return fmu.resolve()


def main(argv: list[str] | None = None) -> int:
    """Command line: build if needed, print the FMU's absolute path last."""
    parser = argparse.ArgumentParser(
        prog="python -m plant_fmu.build", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument(
        "--force", action="store_true", help="rebuild even if the FMU is up to date"
    )
    args = parser.parse_args(argv)
    try:
        path = ensure_built(force=args.force)
    except BuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
