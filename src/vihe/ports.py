"""TCP ports: the viewer's check before it binds, and a free port for tests and benchmarks."""

from __future__ import annotations

import socket

from vihe.errors import VIHEError


def check_port_free(host: str, port: int) -> None:
    """Raise a clear error when ``host:port`` cannot be bound (viser itself would move to another
    port without saying so on the page the user typed)."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise VIHEError(
                f"port {port} on {host} is in use or not available ({exc.strerror}); pick another"
            ) from None


def free_port(host: str = "127.0.0.1") -> int:
    """A port the OS reports free now (tests and benchmarks; another process may still take it)."""
    with socket.socket() as probe:
        probe.bind((host, 0))
        return probe.getsockname()[1]
