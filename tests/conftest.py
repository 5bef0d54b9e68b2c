"""Shared fixtures: the plant FMU, built once per test session from the C sources."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def fmu_path() -> Path:
    """The ThreeTank FMU, (re)built by ``plant_fmu.build.ensure_built`` if missing or stale."""
    from plant_fmu.build import ensure_built

    return ensure_built()
