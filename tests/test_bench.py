"""Every benchmark script starts and explains itself (its imports and arguments stay valid)."""

import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
SCRIPTS = sorted(p for p in BENCH.glob("*.py") if p.name != "common.py")


def test_there_are_benchmarks() -> None:
    assert {p.name for p in SCRIPTS} >= {
        "table1.py",
        "loop_timing.py",
        "serial_rtt.py",
        "certify.py",
        "fmu_step.py",
    }


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_benchmark_help(script: Path) -> None:
    out = subprocess.run(
        [sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "--json" in out.stdout
