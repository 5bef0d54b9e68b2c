"""Plug-ins: the registry's lookup and errors in process; the example packages installed with pip
into a lab's environment (:mod:`lab_env`) and run by the real daemon in child processes.

The lab's controller is checked against the scenario's set point (S3 holds H1 = 0.10 m) on the
plant's true levels; its driver against tankd's own FMU driver on the same scenario, over
pymodbus's real server.
"""

from __future__ import annotations

import json
import re
import subprocess
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hil import Daemon
from lab_env import LabEnv

from daemon.config import ConfigError
from daemon.control.fixed import FixedVoltage
from daemon.control.registry import CONTROLLERS, controllers
from daemon.logs.read import read_log
from daemon.logs.replay import step_arrays
from daemon.model import PlantParams, setpoint_from_spec
from daemon.plugins import PluginError
from daemon.service.client import request
from drivers.registry import drivers

P = PlantParams()


# one worker runs this module: its fixtures (the lab's environment, pip-installed)
# are made once, not on each worker
pytestmark = pytest.mark.xdist_group("plugins")


@pytest.fixture(scope="session")
def lab(tmp_path_factory: pytest.TempPathFactory) -> LabEnv:
    """A lab's environment with examples/tankd-lab and examples/tankd-broken pip-installed."""
    return LabEnv(tmp_path_factory.mktemp("lab") / "venv", ("tankd-lab", "tankd-broken"))


# ------------------------------------------------------------------ the lookup, in process

FACTORIES = """
from daemon.config import ConfigError
from daemon.control.fixed import FixedVoltage

class Named(FixedVoltage):
    name = "something else"

def good(name, table, params):
    return Named(table.get(name, {}).get("volts", 0.7))

def bad_key(name, table, params):
    raise ConfigError(f"controller.{name}.gain = -1 is not allowed: a gain > 0")

def raises(name, table, params):
    raise ZeroDivisionError("division by zero")

def wrong_type(name, table, params):
    return 42

def two_args(table, params):
    return Named(0.7)

not_callable = 3
"""


@pytest.fixture
def factories(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """A module of factories on the path, not installed: its name."""
    (tmp_path / "labfactories.py").write_text(textwrap.dedent(FACTORIES))
    monkeypatch.syspath_prepend(str(tmp_path))
    return "labfactories"


def test_a_builtin_is_found_as_before_and_an_unknown_name_lists_the_choices() -> None:
    assert list(controllers.builtins) == list(CONTROLLERS)
    assert controllers.build("fixed", {"fixed": {"volts": 0.6}}, P).name == "fixed"
    with pytest.raises(ConfigError) as err:
        controllers.build("PID", {}, P)
    assert "controller.name = 'PID' is not allowed" in str(err.value)
    assert "ADP-2" in str(err.value) and "package.module:attr" in str(err.value)
    with pytest.raises(ConfigError, match="service.plant = 'pneumatic'"):
        drivers.build("pneumatic", {}, P)
    assert not drivers.knows("labfactories:good")  # drivers are named, never module:attr


def test_a_module_attr_factory_is_built_and_named_as_asked(factories: str) -> None:
    spec = f"{factories}:good"
    assert controllers.knows(spec)
    ctl = controllers.build(spec, {spec: {"volts": 0.8}}, P)
    assert isinstance(ctl, FixedVoltage) and ctl.volts == 0.8
    assert ctl.name == spec  # the log records it, replay rebuilds from it


@pytest.mark.parametrize(
    "attr, says",
    [
        ("bad_key", "gain = -1 is not allowed: a gain > 0"),
        ("raises", "raised while being built: ZeroDivisionError: division by zero"),
        ("wrong_type", "returned a int, not a daemon.control.base.Controller"),
        ("two_args", "cannot be called as make(name, table, params) -> Controller"),
        ("not_callable", "is a int, not a factory make(name, table, params)"),
        ("missing", "cannot be imported: AttributeError"),
    ],
)
def test_a_failing_factory_is_a_config_error_naming_it(
    factories: str, attr: str, says: str
) -> None:
    spec = f"{factories}:{attr}"
    with pytest.raises(PluginError) as err:
        controllers.build(spec, {}, P)
    assert f"controller plug-in {spec!r} (module:attr {spec})" in str(err.value)
    assert says in str(err.value)


def _dist(site: Path, name: str, entry_points: str) -> None:
    """An installed distribution's metadata (what pip leaves in site-packages)."""
    info = site / f"{name.replace('-', '_')}-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(textwrap.dedent(entry_points))


def test_names_that_clash_are_listed_with_the_problem_and_not_used(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _dist(tmp_path, "lab-a", "[tankd.controllers]\nfixed = a_mod:make\nshared = a_mod:make\n")
    _dist(tmp_path, "lab-b", "[tankd.controllers]\nshared = b_mod:make\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    controllers.refresh()
    try:
        names = controllers.names()
        rows = {(r["name"], r["distribution"]): r for r in controllers.listing()}
    finally:
        monkeypatch.undo()
        controllers.refresh()
    assert names.count("fixed") == 1 and names.count("shared") == 1
    assert rows[("fixed", "tankd")]["status"] == "ok"
    assert "built-in controller's; rename" in rows[("fixed", "lab-a")]["error"]
    first, second = sorted(["lab-a", "lab-b"])
    assert rows[("shared", first)]["status"] == "broken"  # a_mod is not importable
    assert "No module named" in rows[("shared", first)]["error"]
    assert f"already given by {first}" in rows[("shared", second)]["error"]


def test_the_public_import_paths_hold_the_objects_the_daemon_uses() -> None:
    import daemon.config
    import daemon.control.base as cb
    import daemon.model
    import drivers.base as db
    from daemon.estimation.offset_free import OffsetFreeController

    assert {"Controller", "Command", "Estimate", "Equilibrium", "PlantParams"} <= set(cb.__all__)
    assert {"Driver", "Reading", "Status", "PlantFault", "PlantTimeout", "SensorFault"} <= set(
        db.__all__
    )
    assert {"LinkLost", "ProtocolError", "DriverEvent", "ConfigError"} <= set(db.__all__)
    assert cb.Equilibrium is daemon.model.Equilibrium and db.PlantParams is daemon.model.PlantParams
    assert cb.ConfigError is db.ConfigError is daemon.config.ConfigError
    assert issubclass(PluginError, cb.ConfigError)
    assert controllers.base is cb.Controller and drivers.base is db.Driver
    assert issubclass(OffsetFreeController, cb.Controller)
    assert all(issubclass(f, db.PlantFault) for f in (db.PlantTimeout, db.LinkLost))


# ------------------------------------------------------------- the lab's installed packages


@pytest.mark.slow
def test_tankd_plugins_lists_builtins_and_installed_with_their_origin(lab: LabEnv) -> None:
    proc = subprocess.run(lab.tankd("plugins", "--json"), capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    ctl = {r["name"]: r for r in doc["controllers"]}
    drv = {r["name"]: r for r in doc["drivers"]}
    assert set(CONTROLLERS) < set(ctl) and {"fmu", "serial"} < set(drv)
    assert all(ctl[n]["origin"] == "built-in" and ctl[n]["status"] == "ok" for n in CONTROLLERS)
    pi, modbus = ctl["lab-pi"], drv["lab-modbus"]
    for row, target in ((pi, "tankd_lab.pi:make"), (modbus, "tankd_lab.modbus:make")):
        assert row["status"] == "ok" and row["origin"] == "entry point", row
        assert (row["distribution"], row["version"], row["target"]) == (
            "tankd-lab",
            "0.1.0",
            target,
        )
        assert str(lab.root) in row["module_file"]  # the installed copy, not the source tree
    broken = ctl["broken-import"]
    assert broken["status"] == "broken" and broken["distribution"] == "tankd-broken"
    assert "tankd_broken.missing:make" in broken["error"] and "No module named" in broken["error"]
    text = subprocess.run(lab.tankd("plugins"), capture_output=True, text=True).stdout
    assert "lab-pi" in text and "broken" in text and "entry point of tankd-lab 0.1.0" in text


@pytest.mark.slow
def test_run_help_lists_the_installed_plugins_beside_the_builtins(lab: LabEnv) -> None:
    proc = subprocess.run(lab.tankd("run", "--help"), capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    text = " ".join(proc.stdout.split())
    assert "ADP-2" in text and "lab-pi (tankd-lab 0.1.0)" in text
    assert "lab-modbus (tankd-lab 0.1.0)" in text and "{fmu,serial," in text


@pytest.mark.slow
@pytest.mark.parametrize(
    "flags, says",
    [
        (("--controller", "broken-import"), "cannot be imported: ModuleNotFoundError"),
        (("--controller", "broken-type"), "returned a str, not a daemon.control.base.Controller"),
        (("--controller", "broken-raise"), "raised while being built: RuntimeError"),
        (("--plant", "broken-driver"), "returned a FixedVoltage, not a drivers.base.Driver"),
    ],
)
def test_a_broken_plugin_is_exit_2_naming_its_entry_point_and_target(
    lab: LabEnv, tmp_path: Path, flags: tuple[str, str], says: str
) -> None:
    proc = subprocess.run(
        lab.tankd("run", *flags, "--fast", "--duration", "1", "--log-dir", str(tmp_path)),
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert f"plug-in '{flags[1]}' (entry point tankd_broken." in proc.stderr
    assert "of tankd-broken 0.0.1" in proc.stderr and says in proc.stderr
    assert not list(tmp_path.glob("*.mcap"))  # nothing started


def _run(lab: LabEnv, tmp_path: Path, *flags: str, config: str = "") -> Path:
    """``tankd run --fast`` in the lab's environment; its log."""
    args = ["--fast", "--log-dir", str(tmp_path / "logs"), "--socket", str(tmp_path / "s.sock")]
    tmp_path.mkdir(exist_ok=True)
    if config:
        (tmp_path / "run.toml").write_text(textwrap.dedent(config))
        args += ["--config", str(tmp_path / "run.toml")]
    proc = subprocess.run(
        lab.tankd("run", *flags, *args), capture_output=True, text=True, timeout=1200
    )
    assert proc.returncode == 0, proc.stderr
    (log,) = sorted((tmp_path / "logs").glob("*.mcap"))
    return log


def _verify(lab: LabEnv, log: Path) -> dict[str, Any]:
    proc = subprocess.run(
        lab.tankd("replay", "--verify", "--json", str(log)), capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    return dict(json.loads(proc.stdout)["verify"])


@pytest.mark.slow
def test_the_lab_pi_holds_s3_within_2_mm_and_its_log_replays(lab: LabEnv, tmp_path: Path) -> None:
    log_path = _run(lab, tmp_path, "--controller", "lab-pi", "--scenario", "S3")
    log = read_log(log_path)
    a = step_arrays(log)
    assert len(a["k"]) == 25000 and {r["controller"] for r in log.steps} == {"lab-pi"}
    assert log.metadata["config"]["estimator"]["kind"] == "ekf"  # tankd's wrapper around it
    h1 = setpoint_from_spec("H1=0.10", P).h[0]  # S3's set point, from its spec
    assert np.all(a["h_ref"][:, 0] == h1)
    assert np.max(np.abs(a["h_true"][:, 0] - h1)) < 2e-3
    verify = _verify(lab, log_path)
    assert verify["ok"] and verify["steps_compared"] == 25000, verify


@pytest.mark.slow
def test_the_lab_pi_by_module_attr_removes_a_model_mismatch_by_its_own_integral(
    lab: LabEnv, tmp_path: Path
) -> None:
    # the pump 5 % weaker than the model: the model's feedforward alone leaves an offset
    config = f"""
        [driver.fmu.plant]
        kq = {P.kq * 0.95!r}
        [controller."tankd_lab.pi:make"]
        lambda_s = 8.0
    """
    log_path = _run(
        lab,
        tmp_path,
        "--controller",
        "tankd_lab.pi:make",
        "--estimator",
        "none",
        "--scenario",
        "S3",
        config=config,
    )
    a = step_arrays(read_log(log_path))
    h1 = setpoint_from_spec("H1=0.10", P).h[0]
    last = a["t"] >= a["t"][-1] - 50.0
    assert abs(np.mean(a["h_true"][last, 0]) - h1) < 3e-4
    assert np.max(np.abs(a["h_true"][:, 0] - h1)) < 2e-3
    # a held model input would have settled near the weaker pump's level, far from the set point
    u_model = setpoint_from_spec("H1=0.10", P).u
    assert np.mean(a["u"][last]) - u_model > 0.01
    verify = _verify(lab, log_path)
    assert verify["ok"] and verify["steps_compared"] == 25000, verify


def _modbus_sim(lab: LabEnv, *args: str) -> tuple[subprocess.Popen[str], str]:
    """The lab's Modbus server of the FMU plant, once it listens; the configuration to use it."""
    server = subprocess.Popen(
        [str(lab.python), "-m", "tankd_lab.modbus_sim", "--port", "0", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert server.stdout is not None and server.stderr is not None
    line = server.stdout.readline()
    assert line.startswith("listening on 127.0.0.1:"), line or server.stderr.read()
    port = int(line.rsplit(":", 1)[1])
    return (
        server,
        f"""
        [service]
        plant = "lab-modbus"
        [driver.lab-modbus]
        port = {port}
    """,
    )


@pytest.mark.slow
def test_the_modbus_driver_runs_s1_like_the_fmu_driver(lab: LabEnv, tmp_path: Path) -> None:
    server, config = _modbus_sim(lab, "--scenario", "S1")
    port = int(config.rsplit("=", 1)[1])
    try:
        log_path = _run(lab, tmp_path / "modbus", "--scenario", "S1", config=config)
    finally:
        server.terminate()
        out, err = server.communicate(timeout=60)
    reference = _run(lab, tmp_path / "fmu", "--scenario", "S1", "--plant", "fmu")
    log, ref = read_log(log_path), read_log(reference)
    assert log.metadata["driver"] == {
        "name": "lab-modbus",
        "host": "127.0.0.1",
        "port": port,
        "device_id": 1,
    }
    served = re.search(r"served (\d+) commands", out)
    assert served is not None and int(served.group(1)) > len(log.steps), out + err
    a, b = step_arrays(log), step_arrays(ref)
    assert len(a["k"]) == len(b["k"]) == 25000
    assert all(r["interlock"] == "ok" for r in log.steps)
    # the same plant and controller; the registers carry float32 levels and commands
    assert np.max(np.abs(a["h"] - b["h"])) < 1e-4
    assert np.max(np.abs(a["h"][-1] - b["h"][-1])) < 1e-5
    assert np.mean(np.abs(a["u"] - b["u"])) < 1e-3


@pytest.mark.slow
def test_a_campaign_runs_the_plugin_on_its_workers(lab: LabEnv, tmp_path: Path) -> None:
    (tmp_path / "c.toml").write_text(
        textwrap.dedent(
            """
            [campaign]
            runs = 1
            scenarios = ["S3"]
            controllers = ["lab-pi", "fixed"]
            estimators = ["none"]
            plant = "fmu"
            duration = 20.0
            window_s = 5.0
            """
        )
    )
    out = tmp_path / "out.json"
    proc = subprocess.run(
        lab.tankd("campaign", str(tmp_path / "c.toml"), "--workers", "1", "--json", str(out)),
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert proc.returncode == 0, proc.stderr
    runs = {r["controller"]: r for r in json.loads(out.read_text())["runs"]}
    assert set(runs) == {"lab-pi", "fixed"} and runs["lab-pi"]["exit_code"] == 0
    # S3 starts at its set point: the PI keeps it there, the fixed 0.75 V lets H1 drift off
    assert abs(runs["lab-pi"]["offset_m"]) < 5e-4 < abs(runs["fixed"]["offset_m"])


@pytest.mark.slow
def test_the_control_socket_swaps_the_plugin_in_and_the_log_replays(
    lab: LabEnv, tmp_path: Path
) -> None:
    daemon = Daemon(tmp_path, "--scenario", "S3", "--duration", "0")
    daemon.cmd = lab.tankd(*daemon.cmd[3:])  # the same command line in the lab's environment
    with daemon:
        reply = request(daemon.sock, {"cmd": "controller", "name": "lab-pi"}, timeout=60)
        assert reply["ok"], reply
        daemon.wait_k(reply["applied_k"] + 300)
        code, _, err = daemon.stop()
    assert code == 0, err
    (log_path,) = daemon.logs()
    steps = read_log(log_path).steps
    names = [r["controller"] for r in steps]
    k = names.index("lab-pi")
    assert set(names[:k]) == {"fixed"} and set(names[k:]) == {"lab-pi"}
    verify = _verify(lab, log_path)
    assert verify["ok"] and verify["steps_compared"] > 300, verify


@pytest.mark.slow
def test_a_modbus_unit_gone_mid_run_stops_the_pump_and_exits_3(lab: LabEnv, tmp_path: Path) -> None:
    server, config = _modbus_sim(lab, "--scenario", "S1", "--stop-after", "1000")
    try:
        (tmp_path / "run.toml").write_text(textwrap.dedent(config))
        proc = subprocess.run(
            lab.tankd(
                "run",
                "--fast",
                "--config",
                str(tmp_path / "run.toml"),
                "--log-dir",
                str(tmp_path / "logs"),
                "--socket",
                str(tmp_path / "s.sock"),
            ),
            capture_output=True,
            text=True,
            timeout=600,
        )
    finally:
        out, _ = server.communicate(timeout=60)
    assert "served 1000 commands" in out
    assert proc.returncode == 3, proc.stderr
    assert "Traceback" not in proc.stderr
    (log_path,) = sorted((tmp_path / "logs").glob("*.mcap"))
    log = read_log(log_path)
    faults = [e for e in log.events if e["kind"] in ("fault", "interlock")]
    assert faults and any("link" in json.dumps(e).lower() for e in faults), log.events
    assert log.steps[-1]["u"] is None  # the pump in its safe state at the end
