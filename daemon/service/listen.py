"""What every network listener of the service keeps to: this host by default, a warning for an
address other machines reach, and one configuration error for an address it cannot bind.

The live view (:mod:`daemon.service.live`) and the metrics (:mod:`daemon.service.prom`)
bind their own sockets and :mod:`daemon.service.monitor` starts them; the rules they share
live here, below all three, so that neither server imports the part that starts it.
"""

from __future__ import annotations

import ipaddress

from daemon.config import ConfigError

__all__ = ["is_local", "exposure_warning", "listen_error"]


def is_local(host: str) -> bool:
    """True when ``host`` is a loopback address (or ``localhost``): nothing outside this
    machine reaches it."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def exposure_warning(table: str, host: str, port: int) -> str | None:
    """The start-up warning for a listener on an address that other machines reach, or None."""
    if is_local(host):
        return None
    return (
        f"[{table}] listens on {host}:{port}, which other machines can reach (no authentication); "
        f'set {table}.host = "127.0.0.1" and connect through an SSH tunnel or a reverse proxy '
        "(docs/operations.md)"
    )


def listen_error(table: str, host: str, port: int, reason: str, flag: str) -> ConfigError:
    """The configuration error of a listener that cannot bind (port in use, address not on
    this host)."""
    return ConfigError(
        f"{table}.host = {host!r}, {table}.port = {port}: cannot listen there ({reason}); "
        f"choose a free port or an address of this host ([{table}] host/port{flag}), or stop the "
        f"program that holds the port"
    )
