"""A lab's environment for the plug-in tests: a virtual environment of its own in which the
example packages under ``examples/`` are installed with pip, as a lab installs them.

The environment inherits this one's packages (tankd, pymodbus, ...) through a ``.pth`` file
that adds this environment's site directory, so that pip finds the dependencies already
satisfied and installs only the example distribution itself; this environment is left as
it was, and no other test sees the plug-ins (a broken one among them).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

__all__ = ["EXAMPLES", "LabEnv"]

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


class LabEnv:
    """A virtual environment at ``root`` with ``packages`` (folders of ``examples/``) installed."""

    def __init__(self, root: Path, packages: tuple[str, ...]) -> None:
        self.root = root
        subprocess.run(
            [sys.executable, "-m", "venv", "--without-pip", str(root)], check=True, timeout=300
        )
        self.python = root / "bin" / "python"
        own = self.run_python("-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])")
        parent = sysconfig.get_paths()["purelib"]
        (Path(own.stdout.strip()) / "_tankd_parent.pth").write_text(
            f"import site; site.addsitedir({parent!r})\n"
        )
        for name in packages:
            # a copy: the build writes into the source folder, which stays clean this way
            src = shutil.copytree(EXAMPLES / name, root / "src" / name)
            proc = self.run_python("-m", "pip", "install", "-q", str(src), timeout=900)
            assert proc.returncode == 0, f"pip install {name} failed:\n{proc.stderr[-3000:]}"

    def run_python(self, *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
        """This environment's interpreter with ``args``, its output captured."""
        return subprocess.run(
            [str(self.python), *args], capture_output=True, text=True, timeout=timeout
        )

    def tankd(self, *args: str) -> list[str]:
        """The command line of ``tankd ARGS`` in this environment."""
        return [str(self.python), "-m", "daemon", *args]
