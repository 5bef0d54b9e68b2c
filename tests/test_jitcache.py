"""The on-disk cache of compiled kernels: keyed on the package's sources, reused by a second
process.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import daemon
from daemon import _jitcache

ROOT = Path(__file__).resolve().parents[1]

# one ADP step in a fresh process; prints where the kernels came from
_PROBE = """
import json, numpy as np
from daemon import _jitcache
from daemon.control import _adp_jit
from daemon.control.adp import AdpController
from daemon.control.adp_settings import load_settings
from daemon.model import PlantParams, setpoint_from_spec
p = PlantParams(); ref = setpoint_from_spec("H1=0.10", p)
c = AdpController("ADP-2", load_settings({"adp": {"cache_dir": %r}}), p)
c.prepare(ref)
cmd = c.update(np.array([0.12, 0.2, 0.19]), ref)
st = _adp_jit.solve_point.stats
print(json.dumps({"dir": str(_jitcache.CACHE_DIR), "enabled": _jitcache.ENABLED, "u": cmd.u,
                  "hits": sum(st.cache_hits.values()), "misses": sum(st.cache_misses.values())}))
"""


def _probe(env_cache: str, design_dir: Path) -> dict:
    env = {**os.environ, "TANKD_JIT_CACHE": env_cache}
    out = subprocess.run(
        [sys.executable, "-c", _PROBE % str(design_dir)],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_a_second_process_loads_the_kernels_and_computes_the_same_step(tmp_path: Path) -> None:
    first = _probe(str(tmp_path / "jit"), tmp_path / "designs")
    second = _probe(str(tmp_path / "jit"), tmp_path / "designs")
    assert first["enabled"] and Path(first["dir"]).parent == tmp_path / "jit"
    assert (first["hits"], first["misses"]) == (0, 1)
    assert (second["hits"], second["misses"]) == (1, 0)
    assert second["u"] == first["u"]
    assert any(Path(first["dir"]).rglob("*.nbi"))


@pytest.mark.slow
def test_off_and_unwritable_directories_compile_without_caching(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")  # a directory below a regular file cannot be made, not even by root
    for setting in ("off", str(blocker / "jit")):
        got = _probe(setting, tmp_path / "designs")
        assert not got["enabled"] and got["dir"] == "None" and got["misses"] == 1
    # nothing was cached next to the sources either
    assert not list(Path(daemon.__file__).parent.rglob("*.nbi"))


def test_the_key_changes_with_any_source_of_the_package(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pkg = tmp_path / "daemon"
    shutil.copytree(Path(daemon.__file__).parent, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(_jitcache, "_PACKAGE", pkg)
    before = _jitcache.code_hash()
    assert _jitcache.code_hash() == before
    model = pkg / "model" / "_jit.py"
    model.write_text(model.read_text() + "\n# an edit of the model's expressions\n")
    assert _jitcache.code_hash() != before


def test_old_code_versions_are_pruned_and_nothing_else(tmp_path: Path) -> None:
    olds = [f"{i:016x}" for i in range(_jitcache.KEEP + 2)]
    for i, name in enumerate(olds):
        old = tmp_path / name
        old.mkdir()
        os.utime(old, (1_000_000 + i, 1_000_000 + i))
    other = tmp_path / "not-a-version"
    other.mkdir()
    os.utime(other, (1, 1))  # the oldest of all: still not ours to remove
    current = "c" * 16
    target = _jitcache._prepare(tmp_path, current)
    assert target == tmp_path / current
    kept = sorted(p.name for p in tmp_path.iterdir())
    assert kept == sorted([current, "not-a-version", *olds[-(_jitcache.KEEP - 1) :]])


def test_default_location_follows_systemd_and_xdg(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.delenv("TANKD_JIT_CACHE", raising=False)
    monkeypatch.setenv("CACHE_DIRECTORY", str(tmp_path / "sd"))
    assert _jitcache.base_dir() == tmp_path / "sd" / "jit"
    monkeypatch.delenv("CACHE_DIRECTORY")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert _jitcache.base_dir() == tmp_path / "xdg" / "tankd" / "jit"
    monkeypatch.setenv("TANKD_JIT_CACHE", "OFF")
    assert _jitcache.base_dir() is None
    monkeypatch.delenv("TANKD_JIT_CACHE")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.delenv("HOME", raising=False)

    def no_home(cls: type) -> Path:
        raise RuntimeError("Could not determine home directory.")

    monkeypatch.setattr(Path, "home", classmethod(no_home))
    assert _jitcache.base_dir() is None
