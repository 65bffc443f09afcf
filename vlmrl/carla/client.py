"""The one place that imports the `carla` client library, connects to a server, and asks its version.

Everything else in `vlmrl.carla` gets the module from `carla_module()`, so a user without the client sees
one line saying how to install it instead of an ImportError from deep inside a world.
"""

from __future__ import annotations

import socket
import time
from types import ModuleType
from typing import Any

from vlmrl.core.errors import UserError

INSTALL_HINT = "pip install carla==0.9.16 (a core dependency of vlmrl: reinstall vlmrl)"
PROBE_TIMEOUT_S = 2.0  # one version query while waiting for a starting server


def carla_module() -> ModuleType:
    """The `carla` client module; UserError naming the install command when it is missing."""
    try:
        import carla
    except ImportError as exc:
        raise UserError(f"the CARLA client library is not installed ({exc}): {INSTALL_HINT}") from None
    return carla


def how_to_start(port: int) -> str:
    """The hint every 'no server' message ends with."""
    return (
        f"start one with `$CARLA_ROOT/CarlaUE4.sh -RenderOffScreen -quality-level=Low -carla-rpc-port={port}`, "
        "or set carla.carla_root (or $CARLA_ROOT) to let vlmrl start it, or fix carla.host/carla.port"
    )


def make_client(host: str, port: int, timeout_s: float) -> Any:
    """A carla.Client for host:port whose every request times out after timeout_s (it connects lazily)."""
    carla = carla_module()
    try:
        client = carla.Client(host, port, worker_threads=1)
    except RuntimeError as exc:  # e.g. a host name that does not resolve
        raise UserError(
            f"cannot reach a CARLA server at {host}:{port} ({exc}): {how_to_start(port)}"
        ) from None
    client.set_timeout(timeout_s)
    return client


def connect(host: str, port: int, timeout_s: float) -> tuple[Any, str]:
    """(client, server version) once a server answers at host:port; UserError within about timeout_s."""
    started = time.monotonic()
    client = make_client(host, port, timeout_s)
    try:
        version = client.get_server_version()
    except RuntimeError:
        waited = time.monotonic() - started
        raise UserError(
            f"no CARLA server answers at {host}:{port} (waited {waited:.1f} s): {how_to_start(port)}"
        ) from None
    return client, version


def answers(host: str, port: int, timeout_s: float = PROBE_TIMEOUT_S) -> str | None:
    """The server version if a CARLA server answers at host:port within timeout_s, else None."""
    if not port_open(host, port, timeout_s):
        return None
    try:
        return str(make_client(host, port, timeout_s).get_server_version())
    except (RuntimeError, UserError):
        return None


def port_open(host: str, port: int, timeout_s: float = 1.0) -> bool:
    """Whether anything accepts a TCP connection at host:port."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def probe(host: str, port: int, timeout_s: float = 1.0) -> dict[str, Any]:
    """What `vlmrl doctor` reports: reachable, the server's and the client's versions, or why not."""
    try:
        carla = carla_module()
    except UserError as exc:
        return {"reachable": False, "detail": str(exc)}
    client_version = _client_version(carla)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        return {"reachable": False, "client_version": client_version, "detail": exc.strerror or str(exc)}
    try:
        client = make_client(host, port, timeout_s * 3)
        server_version = client.get_server_version()
    except (RuntimeError, UserError) as exc:
        return {
            "reachable": False,
            "client_version": client_version,
            "detail": f"port open but no CARLA answer ({exc})",
        }
    report: dict[str, Any] = {
        "reachable": True,
        "server_version": server_version,
        "client_version": client_version,
    }
    if client_version and server_version != client_version:
        report["detail"] = f"client {client_version} differs from server {server_version}"
    return report


def _client_version(carla: ModuleType) -> str | None:
    try:
        return str(carla.Client("127.0.0.1", 1, worker_threads=1).get_client_version())
    except RuntimeError:
        return None
