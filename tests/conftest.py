"""Shared fixtures: the plant FMU, built once per test session from the C sources.

The caches that tankd keeps between runs (compiled kernels, designs, the built FMU and
firmware) and those of the libraries and tools it runs (Dask's scratch space, matplotlib's
font cache, Hypothesis's examples, mypy's and ruff's caches) go to one folder of the
system's temporary directory while the tests run, never to the user's home or the source
tree; it outlives a session, so that the next one finds the kernels compiled.
A variable set in the environment beforehand wins.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

#: where the tests' caches go (per user: two users of a machine do not share compiled code)
CACHE_ROOT = Path(tempfile.gettempdir()) / f"tankd-tests-{os.getuid()}"

#: variable -> the folder of CACHE_ROOT it names
CACHE_VARIABLES = {
    "TANKD_JIT_CACHE": "jit",
    "TANKD_DESIGN_CACHE": "designs",
    "TANKD_FMU_DIR": "fmu",
    "DASK_TEMPORARY_DIRECTORY": "dask",
    "MPLCONFIGDIR": "matplotlib",
    "MYPY_CACHE_DIR": "mypy",  # else .mypy_cache/ and .ruff_cache/ in the source tree
    "RUFF_CACHE_DIR": "ruff",
    "TANKD_FIRMWARE_BUILD": "firmware",  # else firmware/build/ in the source tree
}


def pytest_configure(config: pytest.Config) -> None:
    from hypothesis.configuration import set_hypothesis_home_dir

    for variable, folder in CACHE_VARIABLES.items():
        os.environ.setdefault(variable, str(CACHE_ROOT / folder))
    set_hypothesis_home_dir(CACHE_ROOT / "hypothesis")  # else .hypothesis/ in the source tree


@pytest.fixture(scope="session")
def fmu_path() -> Path:
    """The ThreeTank FMU, (re)built by ``plant_fmu.build.ensure_built`` if missing or stale."""
    from plant_fmu.build import ensure_built

    return ensure_built()
