"""tankd's pytest plugin (entry point ``pytest11``, name ``tankd``): a lab's own HIL tests.

Fixtures:

- ``tankd_run(**kw) -> Report``: one ``tankd run`` in a child process, to its end; on the
  FMU in fast mode (virtual time), on any other plant in real time;
- ``tankd_daemon(**kw) -> DaemonHandle``: a real-time daemon in a child process, driven
  with ``status()``, ``setpoint(spec)``, ``controller(name)``, ``wait(t)`` and ``stop()``
  (which returns the same report).

Keywords of both: ``scenario``, ``duration``, ``controller``, ``estimator``, ``plant`` (the
simulated plant's own parameters, ``[driver.fmu.plant]``), ``config`` (a TOML path or a
dict of tables, under the keywords), ``setpoint``; ``tankd_run`` also ``fast`` and
``check``. Options: ``--tankd-config FILE`` (a base configuration under every run),
``--tankd-plant NAME`` and ``--tankd-port PORT`` (the same tests on the rig's board).

Failures read well: report figures carry their name and run, so ``assert report.ise <
0.01`` fails with the figure, the bound and the log (``pytest_assertrepr_compare``), as do
``report.assert_within(name, bound)`` and ``report.assert_between(name, lo, hi)``.

Nothing heavy is imported when pytest starts: the runner (:mod:`daemon.testing.hiltest`) and the
log reader are imported by the fixtures when a test first uses one.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from daemon.testing.hilreport import Report
    from daemon.testing.hiltest import DaemonHandle, RunSpec, Target

__all__ = [
    "pytest_addoption",
    "pytest_configure",
    "pytest_report_header",
    "pytest_assertrepr_compare",
    "tankd_target",
    "tankd_run",
    "tankd_daemon",
]


def pytest_addoption(parser: pytest.Parser) -> None:
    """The ``--tankd-*`` options."""
    group = parser.getgroup("tankd", "tankd hardware-in-the-loop tests")
    group.addoption(
        "--tankd-config",
        metavar="FILE",
        type=Path,
        default=None,
        help="a tankd TOML configuration under every run's own (e.g. the rig's deploy file)",
    )
    group.addoption(
        "--tankd-plant",
        metavar="NAME",
        default="fmu",
        help="the plant of every run: fmu (simulated, fast; default) or serial (the board, "
        "real time)",
    )
    group.addoption(
        "--tankd-port",
        metavar="PORT",
        default=None,
        help="the board's serial device for --tankd-plant serial, e.g. /dev/ttyACM0",
    )


def pytest_configure(config: pytest.Config) -> None:
    """Check the options at once: a usage error names the option and the fix."""
    plant, port = config.getoption("tankd_plant"), config.getoption("tankd_port")
    base = config.getoption("tankd_config")
    if plant == "serial" and not port:
        raise pytest.UsageError(
            "--tankd-plant serial needs --tankd-port PORT, the board's serial device "
            "(e.g. --tankd-port /dev/ttyACM0)"
        )
    if port and plant != "serial":
        raise pytest.UsageError(
            f"--tankd-port {port} is only for the board: add --tankd-plant serial"
        )
    if base is not None and not Path(base).is_file():
        raise pytest.UsageError(f"--tankd-config {base}: no such file; give a tankd TOML file")


def pytest_report_header(config: pytest.Config) -> str:
    """One header line: where the tankd fixtures run."""
    plant = config.getoption("tankd_plant")
    mode = "fast, virtual time" if plant == "fmu" else "real time"
    port = config.getoption("tankd_port")
    base = config.getoption("tankd_config")
    return (
        f"tankd: plant {plant}{f' on {port}' if port else ''} ({mode}); "
        f"base configuration {base or 'none'}"
    )


def pytest_assertrepr_compare(config: pytest.Config, op: str, left: Any, right: Any) -> Any:
    """A failed comparison with a report figure: the figure, the bound and the log."""
    from daemon.testing.hilreport import Count, Figure, compare_lines

    if not isinstance(left, (Figure, Count)) and not isinstance(right, (Figure, Count)):
        return None
    return compare_lines(op, left, right)


@pytest.fixture(scope="session")
def tankd_target(pytestconfig: pytest.Config) -> Target:
    """What the session's runs run on (the ``--tankd-*`` options)."""
    from daemon.testing.hiltest import Target

    base = pytestconfig.getoption("tankd_config")
    return Target(
        plant=pytestconfig.getoption("tankd_plant"),
        port=pytestconfig.getoption("tankd_port"),
        config=Path(base).resolve() if base else None,
    )


def _spec(target: Target, kw: dict[str, Any]) -> RunSpec:
    """The run's keywords; a test that sets the simulated plant's parameters is skipped on
    hardware (it has no parameters to set)."""
    from daemon.testing.hiltest import RunSpec

    if kw.get("plant") and not target.simulated:
        pytest.skip(
            f"plant= sets the simulated plant's parameters; the {target.plant} plant is real"
        )
    unknown = sorted(set(kw) - set(RunSpec.__dataclass_fields__))
    if unknown:
        raise TypeError(
            f"unknown keyword(s) {', '.join(unknown)}; allowed: "
            f"{', '.join(RunSpec.__dataclass_fields__)}"
        )
    return RunSpec(**kw)


@pytest.fixture
def tankd_run(tankd_target: Target, tmp_path: Path) -> Callable[..., Report]:
    """``tankd_run(scenario=, duration=, controller=, estimator=, plant=, config=, ...)``:
    one run to its end in a child process; returns its :class:`~daemon.testing.hiltest.Report`.

    ``check=False`` returns the report of a run that exited with an error (a plant fault:
    exit 3) instead of failing.
    """
    from daemon.testing import hiltest

    counter = itertools.count(1)

    def run(check: bool = True, **kw: Any) -> Report:
        if kw.get("duration") == 0:
            raise ValueError(
                "tankd_run runs to the end of the run: give duration > 0 (or none, the "
                "scenario's); for a run until stopped use tankd_daemon"
            )
        spec = _spec(tankd_target, kw)
        return hiltest.run(tmp_path / f"tankd-run-{next(counter)}", tankd_target, spec, check)

    return run


@pytest.fixture
def tankd_daemon(tankd_target: Target, tmp_path: Path) -> Iterator[Callable[..., DaemonHandle]]:
    """``tankd_daemon(scenario=, duration=, controller=, ...)``: a real-time daemon in a
    child process (until ``stop()`` unless ``duration`` is given); returns its handle.

    Daemons a test leaves running are stopped when it ends (killed if they do not stop).
    """
    from daemon.testing import hiltest

    counter = itertools.count(1)
    handles: list[DaemonHandle] = []

    def start(**kw: Any) -> DaemonHandle:
        kw.setdefault("duration", 0)
        spec = _spec(tankd_target, {**kw, "fast": False})
        handle = hiltest.start(tmp_path / f"tankd-daemon-{next(counter)}", tankd_target, spec)
        handles.append(handle)
        return handle

    yield start
    for handle in handles:
        try:
            handle.stop(check=False)
        except Exception:
            handle.kill()
