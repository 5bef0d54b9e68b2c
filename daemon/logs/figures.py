"""Saving a matplotlib figure for a ``--plot FILE`` option, with the error a command reports.

``tankd identify`` and ``tankd replay`` both end a plot so: save, close the figure in every
case, and turn an unwritable path into the command's own typed error naming the option and
the file (never a traceback).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["save_figure"]


def save_figure(fig: Any, path: Path, error: type[Exception]) -> Path:
    """Write ``fig`` to ``path`` and close it; an OS error raises ``error("--plot PATH: why")``."""
    import matplotlib.pyplot as plt

    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise error(f"--plot {path}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return path
