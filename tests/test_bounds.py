"""Bounded input: every value past its documented maximum is refused at load, by a real
``tankd`` child process, with exit code 2 and a message naming the key and what is allowed;
and a long campaign is made one run at a time (constant memory, checked with tracemalloc's
peak against the same campaign ten times shorter).
"""

from __future__ import annotations

import itertools
import subprocess
import tracemalloc
from pathlib import Path

import pytest

from daemon.service.settings import MAX_DURATION_S
from daemon.tools.campaign import MAX_RUNS, load_campaign
from daemon.tools.campaign_plants import draw
from tests.hil import tankd

CAMPAIGN = """
[campaign]
runs = {runs}
seed = 7
scenarios = ["S1", "S2"]
controllers = ["ADP-2", "ADP-1"]
estimators = ["none"]
duration = {duration}
cases = [{{ name = "low C3", C = [1.9e-5, 2.0e-5, 1.0e-5] }}]
[campaign.perturb]
kq = {{ rel_std = 0.03 }}
C = {{ rel_std = 0.05 }}
"""


def refused(tmp: Path, *args: str, config: str = "") -> str:
    """Run ``tankd ARGS`` (with ``config`` as its --config file); assert exit code 2 and
    return stderr. The timeout only stops a hang: a refusal is found at load."""
    extra: list[str] = []
    if config:
        (tmp / "c.toml").write_text(config)
        extra = ["--config", str(tmp / "c.toml")]
    cmd = [*args[:1], *extra, *args[1:]] if args[0] == "run" else list(args)
    proc = subprocess.run(
        tankd(*cmd, "--socket", str(tmp / "s.sock"), "--log-dir", str(tmp / "logs"))
        if args[0] == "run"
        else tankd(*cmd),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr
    assert not (tmp / "logs").exists() or not list((tmp / "logs").glob("*.mcap"))
    return proc.stderr


@pytest.mark.slow
@pytest.mark.parametrize("value", ["1e12", "1e300", "-2"])
def test_a_duration_past_its_maximum_exits_2_naming_the_key(tmp_path: Path, value: str) -> None:
    err = refused(tmp_path, "run", "--fast", "--duration", value)
    assert "service.duration" in err and f"{MAX_DURATION_S:.0e}" in err and "until stopped" in err


@pytest.mark.slow
@pytest.mark.parametrize(
    ("h0", "expected"),
    [
        ("[0.5, 0.5, 0.5]", "[0, 0.35] m"),
        ("[0.1, -0.01, 0.1]", ">= 0"),
        ("[nan, 0.1, 0.1]", "finite"),
        ("[0.1, inf, 0.1]", "finite"),
    ],
)
def test_start_levels_outside_the_tanks_exit_2_naming_the_key(
    tmp_path: Path, h0: str, expected: str
) -> None:
    err = refused(tmp_path, "run", "--fast", config=f"[driver.fmu]\nh0 = {h0}\n")
    assert "driver.fmu.h0" in err and expected in err
    assert "wrong type" not in err


@pytest.mark.slow
@pytest.mark.parametrize(
    ("runs", "duration", "key", "expected"),
    [
        (1_000_000_000, "20.0", "campaign.runs", f"[0, {MAX_RUNS}]"),
        # each below the maximum, but 2 scenarios x 2 controllers x (1 case + draws) runs in all
        (MAX_RUNS, "20.0", "campaign.runs", f"at most {MAX_RUNS} runs in all"),
        (3, "1e12", "campaign.duration", "(0, 86400]"),
        (3, "1e300", "campaign.duration", "(0, 86400]"),
    ],
)
def test_a_campaign_past_its_maxima_exits_2_naming_the_key(
    tmp_path: Path, runs: int, duration: str, key: str, expected: str
) -> None:
    path = tmp_path / "c.toml"
    path.write_text(CAMPAIGN.format(runs=runs, duration=duration))
    err = refused(tmp_path, "campaign", str(path))
    assert key in err and expected in err


def test_duration_zero_is_still_until_stopped(tmp_path: Path) -> None:
    import argparse

    from daemon.service.settings import load_settings

    args = argparse.Namespace(duration=0.0, socket=str(tmp_path / "s.sock"))
    assert load_settings(args).duration is None


def _peak_of_iterating(path: Path, runs: int) -> tuple[int, int]:
    """tracemalloc's peak (bytes) while every run and every task of the campaign is made and
    dropped, and the number of runs."""
    path.write_text(CAMPAIGN.format(runs=runs, duration="20.0"))
    campaign = load_campaign(path)
    tracemalloc.start()
    try:
        n = sum(1 for _ in campaign.runs())
        n_tasks = sum(1 for _ in campaign.tasks())
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert n == n_tasks
    return peak, n


@pytest.mark.slow
def test_a_campaigns_runs_are_made_in_constant_memory(tmp_path: Path) -> None:
    small, n_small = _peak_of_iterating(tmp_path / "small.toml", 100)
    large, n_large = _peak_of_iterating(tmp_path / "large.toml", 1000)
    assert (n_small, n_large) == (4 * 101, 4 * 1001)
    # a list of the runs (a PlantParams each) grows the peak with their number: ten times the
    # runs would add hundreds of kB; made one at a time they cost the same few kB
    assert large <= 1.2 * small + 16_384, (small, large)


def test_the_lazy_runs_are_the_product_in_index_order(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(CAMPAIGN.format(runs=5, duration="20.0"))
    campaign = load_campaign(path)
    runs = campaign.runs()
    # the reference: itertools.product over the axes, the draws made again from (seed, j)
    plants = [("low C3", -1)] + [(f"draw {j}", j) for j in range(5)]
    ref = list(itertools.product(["S1", "S2"], ["ADP-2", "ADP-1"], plants))
    assert len(runs) == len(ref) == 24
    for i, (scenario, controller, (case, j)) in enumerate(ref):
        r = runs[i]
        assert (r.index, r.scenario, r.controller, r.case, r.draw) == (
            i,
            scenario,
            controller,
            case,
            j,
        )
        if j >= 0:
            assert r.params == draw(campaign.nominal, campaign.perturb, 7, j)
    assert runs[-1] == runs[len(ref) - 1] and [r.index for r in runs[2:5]] == [2, 3, 4]
    with pytest.raises(IndexError):
        runs[len(ref)]
