"""The service's lifecycle in process: each step undone by its twin when a later one fails.

Real parts throughout: the project FMU, a real Unix socket in the way, a real file where the
log folder should be, a real TCP port in use; nothing is replaced.
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import sys
from pathlib import Path

import pytest

from daemon.config import ConfigError
from daemon.logs.replay import read_log
from daemon.rt.result import EXIT_FAULT
from daemon.service.parts import build
from daemon.service.run import Lifecycle, Service
from daemon.service.settings import load_settings

SWITCH_US = 300.0  # a switch interval no other test sets: its restoration is visible


def _service(tmp_path: Path, extra: str = "", service: str = "") -> Service:
    cfg = tmp_path / "tankd.toml"
    cfg.write_text(
        f'[service]\nsocket = "{tmp_path / "s.sock"}"\nstatus_line = "off"\nnotify = false\n'
        f"{service}"
        f'[recorder]\ndir = "{tmp_path / "logs"}"\n'
        f"[loop]\nswitch_interval_us = {SWITCH_US}\n{extra}"
    )
    args = argparse.Namespace(config=cfg, controller="fixed", duration=0.2, fast=False)
    return Service(load_settings(args), *build(load_settings(args)))


def _run(service: Service) -> None:
    asyncio.run(service.run())


def _assert_undone(service: Service, tmp_path: Path, before: float) -> None:
    assert service.state is Lifecycle.FINALIZED
    assert sys.getswitchinterval() == before  # the run's own interval is gone
    assert service.driver._session is None  # type: ignore[attr-defined]  # the FMU instance is freed
    assert not (tmp_path / "s.sock").exists()


@pytest.mark.slow
def test_a_run_goes_through_every_state_and_restores_what_it_changed(tmp_path: Path) -> None:
    service = _service(tmp_path)
    before = sys.getswitchinterval()
    assert service.state is Lifecycle.UNCONFIGURED
    code, result = asyncio.run(service.run())
    assert code == 0 and result is not None
    _assert_undone(service, tmp_path, before)
    (path,) = (tmp_path / "logs").glob("*.mcap")
    # 0.2 s is 20 ticks of 10 ms; a loaded host skips some (overruns): the log says which ran
    steps = read_log(path).steps
    assert [s["k"] for s in steps] == list(range(result.steps)) and result.steps >= 1
    ticks = [round(s["t"] / 0.01) for s in steps]
    assert ticks == sorted(set(ticks)) and ticks[-1] < 20
    assert result.steps + result.skipped_ticks >= 20


def test_a_socket_in_use_is_refused_after_the_driver_opened_and_the_driver_is_closed(
    tmp_path: Path,
) -> None:
    service = _service(tmp_path)
    before = sys.getswitchinterval()
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as other:
        other.bind(str(tmp_path / "s.sock"))
        other.listen()
        with pytest.raises(ConfigError, match="in use by a running tankd"):
            _run(service)
        assert service.state is Lifecycle.FINALIZED
        assert sys.getswitchinterval() == before
        assert service.driver._session is None  # type: ignore[attr-defined]  # freed
    assert not (tmp_path / "logs").exists()  # refused before the log


@pytest.mark.slow
def test_a_log_that_cannot_open_closes_the_listeners_and_the_driver(tmp_path: Path) -> None:
    with socket.socket() as busy:  # the metrics port is free again once the run is undone
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
    service = _service(tmp_path, f"[metrics]\nenabled = true\nport = {port}\n")
    (tmp_path / "logs").write_text("a file where the log folder should be")
    before = sys.getswitchinterval()
    with pytest.raises(ConfigError, match="recorder.dir"):
        _run(service)
    _assert_undone(service, tmp_path, before)
    with socket.socket() as again:
        again.bind(("127.0.0.1", port))  # the metrics listener was closed


@pytest.mark.slow
def test_a_board_that_cannot_be_opened_exits_3_and_leaves_nothing_open(tmp_path: Path) -> None:
    service = _service(
        tmp_path, f'[driver.serial]\nport = "{tmp_path / "tty"}"\n', service='plant = "serial"\n'
    )
    before = sys.getswitchinterval()
    code, result = asyncio.run(service.run())
    assert (code, result) == (EXIT_FAULT, None)
    assert service.state is Lifecycle.FINALIZED and sys.getswitchinterval() == before
    assert not (tmp_path / "s.sock").exists() and not (tmp_path / "logs").exists()
