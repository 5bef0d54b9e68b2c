"""Hardware-in-the-loop tests of a lab's own: a real ``tankd run`` in a child process, its
log read back as a :class:`~daemon.testing.hilreport.Report` (the machinery behind the ``tankd_run``
and ``tankd_daemon`` fixtures of :mod:`daemon.testing.pytest_plugin`, usable without pytest too).

A run is configured the way an operator configures one: a TOML file (the base file, the
test's ``config`` over it, the simulated plant's parameters as ``[driver.fmu.plant]``)
and the ``tankd run`` flags for the rest. Its output and log stay in the run's folder.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from daemon.service import client
from daemon.testing.hilreport import Report, RunFailed, read_report

__all__ = ["RunSpec", "Target", "DaemonHandle", "run", "start", "toml_text"]


@dataclass(frozen=True)
class Target:
    """What every run of a test session runs on: the ``--tankd-*`` options.

    ``plant`` is the ``--plant`` of ``tankd run`` (``fmu``: simulated, fast by default;
    anything else is real hardware in real time), ``port`` its ``--port``, ``config`` the
    base TOML file under every run's own configuration.
    """

    plant: str = "fmu"
    port: str | None = None
    config: Path | None = None

    @property
    def simulated(self) -> bool:
        """Whether the plant is the FMU (true levels logged, parameters settable)."""
        return self.plant == "fmu"


@dataclass(frozen=True)
class RunSpec:
    """The keywords of one run (None: the configuration's value, else the daemon's default)."""

    scenario: str | None = None
    duration: float | None = None
    controller: str | None = None
    estimator: str | None = None
    plant: Mapping[str, Any] | None = None
    config: str | Path | Mapping[str, Any] | None = None
    setpoint: str | None = None
    fast: bool | None = None
    extra_args: tuple[str, ...] = ()


# ----------------------------------------------------------------------------- configuration


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` on ``base``, tables merged key by key (arrays and values replaced)."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


def _key(name: str) -> str:
    return name if re.fullmatch(r"[A-Za-z0-9_-]+", name) else json.dumps(name)


def _literal(value: Any) -> str:
    """``value`` as a TOML value: tables inline, arrays of them too."""
    from daemon.service.example_config import toml_value

    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{_key(k)} = {_literal(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_literal(v) for v in value) + "]"
    return toml_value(value)


def toml_text(data: Mapping[str, Any]) -> str:
    """``data`` as TOML: one dotted key per value (``driver.fmu.plant.kq = ...``)."""
    lines: list[str] = []

    def walk(prefix: str, table: Mapping[str, Any]) -> None:
        for key, value in table.items():
            dotted = f"{prefix}{_key(str(key))}"
            if isinstance(value, Mapping) and value:
                walk(dotted + ".", value)
            else:
                lines.append(f"{dotted} = {_literal(value)}")

    walk("", data)
    return "\n".join(lines) + "\n"


def compose_config(target: Target, spec: RunSpec) -> dict[str, Any]:
    """The run's configuration file: the target's base file, the test's ``config`` over it,
    the simulated plant's parameters (``plant=``) as ``[driver.fmu.plant]`` over both."""
    from daemon.config import read_toml

    data: dict[str, Any] = read_toml(target.config) if target.config else {}
    if isinstance(spec.config, Mapping):
        data = _merge(data, spec.config)
    elif spec.config is not None:
        data = _merge(data, read_toml(spec.config))
    if spec.plant:
        data = _merge(data, {"driver": {"fmu": {"plant": dict(spec.plant)}}})
    return data


def command(target: Target, spec: RunSpec, config: Path, log_dir: Path, sock: Path) -> list[str]:
    """The ``tankd run`` command line of one run."""
    fast = target.simulated if spec.fast is None else spec.fast
    flags: dict[str, Any] = {
        "--config": config,
        "--plant": target.plant,
        "--port": target.port,
        "--scenario": spec.scenario,
        "--duration": spec.duration,
        "--controller": spec.controller,
        "--estimator": spec.estimator,
        "--setpoint": spec.setpoint,
        "--log-dir": log_dir,
        "--socket": sock,
    }
    args = [x for flag, v in flags.items() if v is not None for x in (flag, str(v))]
    fast_flag = ["--fast"] if fast else []
    return [sys.executable, "-m", "daemon", "run", *args, *fast_flag, *spec.extra_args]


# ----------------------------------------------------------------------------- running


class _Workdir:
    """One run's files: its configuration and logs under ``root``, its socket in a short
    folder of its own (a Unix socket's path is limited to about 100 bytes)."""

    def __init__(self, root: Path, target: Target, spec: RunSpec) -> None:
        root.mkdir(parents=True, exist_ok=True)
        self.root = root
        self.log_dir = root / "logs"
        self.config = root / "tankd.toml"
        self.config.write_text(toml_text(compose_config(target, spec)))
        self._sock_dir = Path(tempfile.mkdtemp(prefix="tankd-"))
        self.sock = self._sock_dir / "tankd.sock"
        self.out, self.err = root / "stdout.txt", root / "stderr.txt"
        self.cmd = command(target, spec, self.config, self.log_dir, self.sock)

    def logs(self) -> list[Path]:
        return sorted(self.log_dir.glob("*.mcap"), key=lambda p: (p.stat().st_mtime_ns, p.name))

    def finish(self, code: int, check: bool) -> Report:
        """The report, or :class:`RunFailed` for an error exit (``check``) or no log."""
        shutil.rmtree(self._sock_dir, ignore_errors=True)
        out, err = self.out.read_text(), self.err.read_text()
        logs = self.logs()
        if (check and code != 0) or not logs:
            tail = "\n".join(err.splitlines()[-15:])
            raise RunFailed(
                f"tankd run exited {code}{'' if logs else ' without a log'}: "
                f"{' '.join(self.cmd)}\n{tail}\n(configuration {self.config}, output in "
                f"{self.root})"
            )
        return read_report(logs, code, out, err)


def run(root: Path, target: Target, spec: RunSpec, check: bool = True) -> Report:
    """Run ``tankd run`` to its end in a child process; its report. ``check``: an exit code
    other than 0 raises :class:`RunFailed` (else the report has it, a log permitting)."""
    work = _Workdir(root, target, spec)
    with open(work.out, "w") as out, open(work.err, "w") as err:
        code = subprocess.run(work.cmd, stdout=out, stderr=err, env=_env()).returncode
    return work.finish(code, check)


def _env() -> dict[str, str]:
    """The child's environment: no status line (its output goes to files)."""
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


class DaemonHandle:
    """A daemon started by :func:`start`, driven over its control socket."""

    def __init__(self, work: _Workdir, proc: subprocess.Popen[bytes]) -> None:
        self._work, self.proc = work, proc
        self.socket = work.sock
        self.report: Report | None = None

    def status(self) -> dict[str, Any]:
        """The status reply (``tankd status --json``): k, t, h, h_ref, u, controller..."""
        return client.status(self.socket)

    def setpoint(self, spec: str) -> dict[str, Any]:
        """Change the set point (``H3=0.20`` or ``H1,H2,H3``); returns once a cycle applies
        it. :class:`daemon.service.client.RequestRefused` with the daemon's message if refused."""
        return client.setpoint(spec, self.socket)

    def controller(self, name: str) -> dict[str, Any]:
        """Swap the controller for ``name``; returns once a cycle applies it."""
        return client.controller(name, self.socket)

    def wait(self, t: float, poll_s: float = 0.05) -> dict[str, Any]:
        """Wait until the loop's plant time reaches ``t`` (s); the status then. Raises
        :class:`RunFailed` if the daemon ends first."""
        while True:
            if self.proc.poll() is not None:
                raise RunFailed(f"tankd ended (exit {self.proc.returncode}) before t = {t} s")
            now = self.status()
            if now["t"] >= t:
                return now
            time.sleep(poll_s)

    def stop(self, timeout: float = 120.0, check: bool = True) -> Report:
        """Stop the daemon (pump stopped, log finished), wait for it to end; its report."""
        if self.report is not None:
            return self.report
        if self.proc.poll() is None:
            with contextlib.suppress(client.ClientError):  # ending by itself: see its exit code
                client.stop(self.socket)
            self.proc.wait(timeout)
        self.report = self._work.finish(self.proc.returncode, check)
        return self.report

    def kill(self) -> None:
        """End a daemon that did not stop (a test's failure left it running)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def start(root: Path, target: Target, spec: RunSpec, timeout: float = 300.0) -> DaemonHandle:
    """Start ``tankd run`` (real time) in a child process; the handle once its loop runs
    (its status answers with k > 0)."""
    work = _Workdir(root, target, spec)
    with open(work.out, "w") as out, open(work.err, "w") as err:
        proc = subprocess.Popen(work.cmd, stdout=out, stderr=err, env=_env())
    handle = DaemonHandle(work, proc)
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            if handle.status()["k"] > 0:
                return handle
        except client.ClientError:
            pass  # not listening yet
        time.sleep(0.05)
    if proc.poll() is not None:
        work.finish(proc.returncode, True)  # raises RunFailed with its stderr
    handle.kill()
    raise RunFailed(
        f"tankd did not start within {timeout:g} s: {' '.join(work.cmd)} (output in {work.root})"
    )
