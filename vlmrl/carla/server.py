"""Starting and stopping a CARLA server that vlmrl owns: exactly the process group it started, nothing else.

The reference launched `CarlaUE4.sh` with a fixed 5 s sleep (so `load_world` often timed out on a
server still starting), terminated only the shell script (so the `CarlaUE4-Linux-Shipping` child lived
on) and cleaned up with `killall -9`, which killed every CARLA server on the machine. Here the script
runs in a new session, so it and every child share one process group that belongs to this server
alone; `stop()` signals that group and no other; the start waits until the server answers.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
import weakref
from pathlib import Path

from vlmrl.carla.client import answers, port_open
from vlmrl.core.errors import UserError

LAUNCHERS = ("CarlaUE4.sh", "CarlaUnreal.sh", "CarlaUE4.exe", "CarlaUnreal.exe")  # 0.9.x, 0.10 (UE5), Windows
POLL_S = 1.0
STOP_GRACE_S = 15.0
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1", "0.0.0.0")

_RUNNING: weakref.WeakSet[CarlaServer] = weakref.WeakSet()


def carla_root(configured: str | None) -> Path | None:
    """The CARLA install to start servers from: the configured one, else $CARLA_ROOT, else None."""
    value = configured or os.environ.get("CARLA_ROOT")
    return Path(value).expanduser() if value else None


def find_launcher(root: Path) -> Path:
    """The server start script of a CARLA install; UserError naming what was looked for."""
    if not root.is_dir():
        raise UserError(
            f"CARLA root {root} is not a folder: set carla.carla_root or $CARLA_ROOT to a CARLA install"
        )
    for name in LAUNCHERS:
        if (root / name).is_file():
            return root / name
    raise UserError(
        f"CARLA root {root} has no server launcher ({', '.join(LAUNCHERS)}): point carla.carla_root or "
        "$CARLA_ROOT at the folder of a CARLA release (the one holding CarlaUE4.sh)"
    )


def is_local(host: str) -> bool:
    """Whether host names this machine (only then can vlmrl start the server)."""
    return host in LOCAL_HOSTS


class CarlaServer:
    """One CARLA server process started by vlmrl on `port` (its streaming port is port + 1)."""

    def __init__(
        self,
        root: Path,
        port: int,
        *,
        log_path: Path | None = None,
        quality: str = "Low",
        extra_args: tuple[str, ...] = (),
    ) -> None:
        self.launcher = find_launcher(root)
        self.port = port
        self.quality = quality
        self.extra_args = tuple(extra_args)
        self.log_path = log_path or Path(tempfile.gettempdir()) / f"vlmrl-carla-{port}.log"
        self.process: subprocess.Popen | None = None

    def command(self) -> list[str]:
        """Off-screen rendering, low quality, the given RPC port (streaming = port + 1), no sound."""
        prefix = [] if self.launcher.suffix == ".exe" or os.access(self.launcher, os.X_OK) else ["bash"]
        return [
            *prefix,
            str(self.launcher),
            "-RenderOffScreen",
            f"-quality-level={self.quality}",
            f"-carla-rpc-port={self.port}",
            "-nosound",
            *self.extra_args,
        ]

    @property
    def pid(self) -> int | None:
        """The launcher's process id (also its process group's id), None before start."""
        return self.process.pid if self.process is not None else None

    def alive(self) -> bool:
        """Whether the started launcher process still runs."""
        return self.process is not None and self.process.poll() is None

    def start(self, host: str = "127.0.0.1") -> None:
        """Launch the server; UserError when its ports are taken (another server would be hit)."""
        for port in (self.port, self.port + 1):
            if port_open(host, port, 0.5):
                raise UserError(
                    f"port {port} on {host} is already in use: cannot start a CARLA server on carla port "
                    f"{self.port}; stop what listens there or choose another carla.port"
                )
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log:
            kwargs: dict = {"start_new_session": True} if sys.platform != "win32" else {}
            self.process = subprocess.Popen(
                self.command(),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=self.launcher.parent,
                **kwargs,
            )
        _RUNNING.add(self)

    def wait_until_ready(self, host: str, timeout_s: float) -> str:
        """The server's version once it answers; UserError if it exits or stays silent for timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            if not self.alive():
                code = self.process.returncode if self.process is not None else None
                raise UserError(
                    f"the CARLA server started from {self.launcher} on port {self.port} exited with code "
                    f"{code} before answering: see its log {self.log_path}"
                )
            version = answers(host, self.port)
            if version is not None:
                return version
            if time.monotonic() >= deadline:
                self.stop()
                raise UserError(
                    f"the CARLA server started from {self.launcher} did not answer on port {self.port} within "
                    f"{timeout_s:g} s (stopped it): see its log {self.log_path}, or raise carla.startup_timeout_s"
                )
            time.sleep(POLL_S)

    def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        """Terminate the started process group (the launcher and its children, only those); kill it after grace_s."""
        process, self.process = self.process, None
        _RUNNING.discard(self)
        if process is None:
            return
        if sys.platform == "win32":
            process.terminate()
            process.wait(timeout=grace_s)
            return
        group = process.pid  # start_new_session made the launcher the leader of its own group
        _signal_group(group, signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(timeout=grace_s)
        # Children (the Unreal binary) may outlive the script: wait for the whole group, then kill it.
        deadline = time.monotonic() + grace_s
        while _group_alive(group) and time.monotonic() < deadline:
            time.sleep(0.1)
        if _group_alive(group):
            _signal_group(group, signal.SIGKILL)
        if process.poll() is None:
            process.wait(timeout=grace_s)


def _signal_group(group: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(group, sig)


def _group_alive(group: int) -> bool:
    try:
        os.killpg(group, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@atexit.register
def _stop_started_servers() -> None:
    """A crashing run still stops the servers it started (never any other)."""
    for server in list(_RUNNING):
        server.stop(grace_s=5.0)
