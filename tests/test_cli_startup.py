"""The light commands load light modules: ``tankd --help``, ``status`` and ``setpoint`` import
none of the heavy libraries, checked in ``sys.modules`` of a child process (the start-up
times themselves are measured by ``bench/startup.py``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from daemon.cli import COMMANDS

#: the libraries that take most of a heavy command's start-up
HEAVY = ("numpy", "numba", "scipy", "mcap", "casadi", "dask", "fmpy", "serial")

#: runs ``tankd ARGS`` in-process, then prints its exit code and the top-level packages loaded
PROBE = """
import json, sys
from daemon.cli import main
sys.argv = ["tankd", *sys.argv[1:]]
try:
    code = main()
except SystemExit as exc:
    code = exc.code
print(json.dumps({"code": code, "modules": sorted({m.split(".")[0] for m in sys.modules})}),
      file=sys.__stderr__)
"""

#: each light command with arguments ({sock}: a socket that does not exist)
LIGHT = {
    "--help": ["--help"],
    "status": ["status", "--socket", "{sock}"],
    "setpoint": ["setpoint", "H1=0.10", "--socket", "{sock}"],
    "stop": ["stop", "--socket", "{sock}"],
    "controller": ["controller", "fixed", "--socket", "{sock}"],
}


def _probe(args: list[str]) -> tuple[dict[str, object], str]:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, *args], capture_output=True, text=True, timeout=120
    )
    *text, last = out.stderr.strip().splitlines()
    return json.loads(last), "\n".join(text)


@pytest.mark.parametrize("name", LIGHT)
def test_a_light_command_imports_no_heavy_library(name: str, tmp_path: Path) -> None:
    if name != "--help" and name not in COMMANDS:
        pytest.skip(f"tankd {name} is not a command of this tree")
    sock = tmp_path / "absent.sock"
    result, stderr = _probe([a.format(sock=sock) for a in LIGHT[name]])
    modules = result["modules"]
    assert isinstance(modules, list)
    assert "daemon" in modules  # the probe did run the command line
    assert not set(HEAVY) & set(modules), sorted(set(HEAVY) & set(modules))
    if name == "--help":
        assert result["code"] == 0
        return
    # no daemon at that socket: one clear line that names the socket and the fix
    assert result["code"] == 1, stderr
    assert stderr == (
        f"tankd {LIGHT[name][0]}: error: no tankd is running at {sock} (no such socket); "
        "start one with 'tankd run' or give its socket with --socket"
    )


def test_the_probe_sees_a_heavy_import() -> None:
    """The check above can fail: a command that loads the model shows numpy."""
    result, _ = _probe(["config"])
    assert "numpy" in result["modules"]
