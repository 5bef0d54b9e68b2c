"""``tankd plugins``: the controllers and drivers found, built-in and installed, and why a
broken one cannot be used (:mod:`daemon.plugins` does the finding)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from typing import Any

from daemon.control.registry import controllers
from daemon.plugins import Registry
from drivers.registry import drivers


def _registries() -> Iterator[tuple[str, Registry[Any]]]:
    yield "controllers", controllers
    yield "drivers", drivers


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``tankd plugins``."""
    parser.add_argument("--json", action="store_true", help="print the listing as JSON")


def _text(listing: dict[str, list[dict[str, Any]]]) -> str:
    lines = []
    for kind, rows in listing.items():
        lines.append(f"{kind}:")
        for r in rows:
            where = (
                r["origin"]
                if r["origin"] == "built-in"
                else (f"{r['origin']} of {r['distribution']} {r['version']}")
            )
            lines.append(f"  {r['name']:<14} {r['status']:<7} {r['target']}  ({where})")
            if r["status"] == "broken":
                lines.append(f"  {'':<14} error: {r['error']}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    """``tankd plugins``: the controllers and drivers found; a broken one is listed with its
    error (exit 0: the listing itself succeeded)."""
    listing = {kind: reg.listing() for kind, reg in _registries()}
    print(json.dumps(listing, indent=2) if args.json else _text(listing))
    return 0
