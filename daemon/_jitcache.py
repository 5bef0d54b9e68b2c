"""Where compiled (numba) kernels are cached on disk, so that a process start does not recompile
them.

Compiling the model and ADP kernels takes seconds of CPU at each process start: it delays
the daemon's READY and every ``tankd`` command that runs a controller. numba can cache
compiled code on disk, but it keys that cache on the defining file alone: the kernels
inline the model's expressions from ``daemon/model/_expr.py``, so an edit there would silently
run a stale kernel. Here the cache lives in a directory named by a hash of every source
file of the ``daemon`` package and of the numba and Python versions: any code change gives
a fresh directory, and a stale kernel cannot be found.

``TANKD_JIT_CACHE`` chooses the base directory (``off`` disables the cache); by default it
is ``$CACHE_DIRECTORY`` (set by systemd's ``CacheDirectory=``), else
``$XDG_CACHE_HOME/tankd/jit``, else ``~/.cache/tankd/jit``. If the directory cannot be
written, kernels are compiled at each start (never cached next to the sources).
The newest :data:`KEEP` code versions are kept; older directories are removed.

Import this module before any kernel is defined: :data:`ENABLED` is the ``cache=`` flag of
every ``numba.njit`` in the project.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import sys
from pathlib import Path
from typing import Any

import numba

__all__ = ["ENABLED", "CACHE_DIR", "code_hash", "base_dir"]

#: code versions whose caches are kept side by side (several installs may share one home)
KEEP = 4

_PACKAGE = Path(__file__).resolve().parent
#: the name of one code version's directory (:func:`code_hash`); nothing else is pruned
_VERSION_NAME = re.compile(r"[0-9a-f]{16}")


def code_hash() -> str:
    """SHA-256 (hex, 16 digits) of the package's sources and the numba and Python versions."""
    h = hashlib.sha256()
    h.update(f"numba {numba.__version__} python {sys.version}".encode())
    for path in sorted(_PACKAGE.rglob("*.py")):
        h.update(str(path.relative_to(_PACKAGE)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def base_dir() -> Path | None:
    """The configured base directory of the cache, or None (``TANKD_JIT_CACHE=off``, or no home
    directory).
    """
    env = os.environ.get("TANKD_JIT_CACHE", "").strip()
    if env.lower() == "off":
        return None
    if env:
        return Path(env).expanduser()
    if os.environ.get("CACHE_DIRECTORY"):  # systemd CacheDirectory=; the first if several
        return Path(os.environ["CACHE_DIRECTORY"].split(":")[0]) / "jit"
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg:
        return Path(xdg) / "tankd" / "jit"
    try:
        return Path.home() / ".cache" / "tankd" / "jit"
    except RuntimeError:  # no HOME and no password entry: nowhere to cache
        return None


def _prepare(base: Path, key: str) -> Path | None:
    """Create ``base/key`` (writable) and drop the oldest sibling versions; None if that fails.

    Only directories named like a version are pruned: ``TANKD_JIT_CACHE`` may point into a
    directory that holds other things.
    """
    target = base / key
    try:
        target.mkdir(parents=True, exist_ok=True)
        probe = target / f".probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
        os.utime(target)  # the newest in use, for the pruning below
    except OSError:
        return None
    try:
        versions = sorted(
            (
                p
                for p in base.iterdir()
                if p.is_dir() and p != target and _VERSION_NAME.fullmatch(p.name)
            ),
            key=lambda p: p.stat().st_mtime,
            reverse=True,
        )
        for old in versions[KEEP - 1 :]:
            shutil.rmtree(old, ignore_errors=True)
    except OSError:
        pass  # pruning is housekeeping: a failure must not stop the caching
    return target


def _configure() -> Path | None:
    base = base_dir()
    target = None if base is None else _prepare(base, code_hash())
    if target is not None:
        config: Any = numba.config  # its settings are module attributes made at import
        config.CACHE_DIR = str(target)
    return target


#: the directory in use, or None (cache off or not writable: compile at each start)
CACHE_DIR: Path | None = _configure()
#: the ``cache=`` flag of the project's kernels
ENABLED: bool = CACHE_DIR is not None
