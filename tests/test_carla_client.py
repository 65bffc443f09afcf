"""Connecting, configuration, `vlmrl doctor` and the server lifecycle, all without a CARLA server: a real
carla.Client against a port nothing listens on, and, for process handling only, a stand-in launcher
script (it answers no CARLA request; it stands for the process tree `CarlaUE4.sh` starts)."""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import time

import pytest

from vlmrl.carla.client import answers, carla_module, connect, probe
from vlmrl.carla.server import CarlaServer, carla_root, find_launcher
from vlmrl.cli import main
from vlmrl.config import CarlaConfig, load_config
from vlmrl.core.errors import UserError

carla = pytest.importorskip("carla", reason="the carla client library is not installed")


@pytest.fixture
def closed_port() -> int:
    """A local port nothing listens on (bound, then released), low enough that its streaming, parallel-env
    and Traffic Manager ports (+1, +10 k, +6000) stay valid."""
    rng = random.Random()
    for _ in range(200):
        port = rng.randrange(20000, 30000, 10)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        return port
    raise RuntimeError("no free local port found between 20000 and 30000")


def test_connect_to_a_closed_port_fails_within_the_timeout_in_one_line(closed_port):
    started = time.monotonic()
    with pytest.raises(UserError) as caught:
        connect("127.0.0.1", closed_port, 1.0)
    assert time.monotonic() - started < 3.0
    message = str(caught.value)
    assert len(message.splitlines()) == 1
    assert f"127.0.0.1:{closed_port}" in message and "CarlaUE4.sh" in message and "CARLA_ROOT" in message
    assert answers("127.0.0.1", closed_port) is None


def test_train_on_carla_without_a_server_exits_2_with_one_line(closed_port, tmp_path, capsys):
    run_dir = tmp_path / "run"
    started = time.monotonic()
    code = main(
        [
            "train", "--config", "tirl_sac", "--steps", "10", "--run-dir", str(run_dir),
            "--set", "env.world=carla", "--set", f"carla.port={closed_port}",
            "--set", "carla.timeout_s=1", "--set", "carla.launch=never",
        ]
    )  # fmt: skip
    assert code == 2
    assert time.monotonic() - started < 30.0
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("vlmrl: error")]
    assert len(errors) == 1 and f"127.0.0.1:{closed_port}" in errors[0] and "CarlaUE4.sh" in errors[0]


def test_make_env_on_carla_without_a_server_raises_the_same_line(closed_port):
    from vlmrl.worlds import make_env

    config = CarlaConfig.model_validate({"port": closed_port, "timeout_s": 1.0, "launch": "never"})
    with pytest.raises(UserError, match=f"no CARLA server answers at 127.0.0.1:{closed_port}"):
        make_env("grid_small", world="carla", world_kwargs={"carla": config})


def test_check_world_probes_every_envs_port(closed_port):
    from vlmrl.worlds import check_world

    check_world("carla")  # the client is installed
    config = CarlaConfig.model_validate({"port": closed_port, "timeout_s": 1.0, "launch": "never"})
    with pytest.raises(UserError, match=f"127.0.0.1:{closed_port}"):
        check_world("carla", config, n_envs=2)
    with pytest.raises(UserError, match="unknown world"):
        check_world("gazebo")


def test_check_world_covers_the_validation_server_when_validation_is_on(closed_port):
    from vlmrl.worlds import check_world, server_ports

    config = CarlaConfig.model_validate({"port": closed_port, "timeout_s": 1.0, "launch": "never"})
    assert server_ports(config, 2) == [closed_port, closed_port + 10]
    assert server_ports(config, 2, validation=True) == [closed_port, closed_port + 10, closed_port + 20]
    near_limit = CarlaConfig.model_validate({"port": 65535 - 6000 - 5, "timeout_s": 1.0, "launch": "never"})
    with pytest.raises(
        UserError, match=r"validation's CARLA server \(slot 1, after the training envs'\).*65535"
    ):
        check_world("carla", near_limit, n_envs=1, validation=True)  # refused before any connection
    with pytest.raises(UserError, match=f"no CARLA server answers at 127.0.0.1:{65535 - 6000 - 5} "):
        check_world("carla", near_limit, n_envs=1)  # without validation one server is enough


def test_a_missing_client_library_is_one_line_with_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "carla", None)  # what `import carla` sees without the package
    with pytest.raises(UserError, match=r"pip install carla==0\.9\.16"):
        carla_module()
    assert "pip install carla" in probe("127.0.0.1", 1)["detail"]


def test_ports_per_env():
    config = CarlaConfig.model_validate({})
    assert [config.port_for(k) for k in range(3)] == [2000, 2010, 2020]
    assert [config.tm_port_for(k) for k in range(3)] == [8000, 8010, 8020]
    explicit = load_config(None, ["carla.ports=[2000,2005,3000]"]).carla
    assert [explicit.port_for(k) for k in range(3)] == [2000, 2005, 3000]
    with pytest.raises(UserError, match="lists 3 ports but env 3 needs one"):
        explicit.port_for(3)
    with pytest.raises(UserError, match="exceed 65535"):
        CarlaConfig.model_validate({"port": 60000}).port_for(0)
    with pytest.raises(UserError, match="port_stride"):
        load_config(None, ["carla.port_stride=1"])
    with pytest.raises(UserError, match="frame_source"):
        load_config(None, ["carla.frame_source=lidar"])


def test_doctor_reports_each_parallel_envs_server(closed_port, capsys):
    assert main(["doctor", "--port", str(closed_port), "--n-envs", "2", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    servers = report["carla_servers"]
    assert [s["port"] for s in servers] == [closed_port, closed_port + 10]
    assert not any(s["reachable"] for s in servers)
    assert servers[0]["client_version"] == carla.Client("127.0.0.1", 1).get_client_version()
    assert main(["doctor", "--port", str(closed_port)]) == 0
    assert f"127.0.0.1:{closed_port} not reachable" in capsys.readouterr().out


# ------------------------------------------------------------------------------- server lifecycle

LAUNCHER = """#!/bin/bash
# Stand-in for CarlaUE4.sh: records its arguments, then runs a child the way the real script runs
# CarlaUE4-Linux-Shipping, and waits for it.
echo "$@" > "$(dirname "$0")/args.txt"
sleep 300 &
echo $! > "$(dirname "$0")/child.pid"
wait
"""


def make_root(tmp_path, body: str = LAUNCHER):
    root = tmp_path / "CARLA_0.9.16"
    root.mkdir(parents=True)
    launcher = root / "CarlaUE4.sh"
    launcher.write_text(body)
    launcher.chmod(0o755)
    return root


def wait_for(path, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while not (path.is_file() and path.read_text().strip()):
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.02)
    return path.read_text().strip()


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as stat:  # a zombie is dead
        return stat.read().split()[2] != "Z"


@pytest.mark.skipif(sys.platform == "win32", reason="process groups are POSIX")
def test_stop_ends_exactly_the_started_process_tree_and_no_other_carla(tmp_path, closed_port):
    root = make_root(tmp_path)
    other_root = make_root(tmp_path / "other")  # another user's "CARLA" with the same process names
    other = subprocess.Popen([str(find_launcher(other_root))], start_new_session=True)
    server = CarlaServer(
        root, closed_port, log_path=tmp_path / "carla.log", extra_args=("-graphicsadapter=1",)
    )
    try:
        server.start()
        args = wait_for(root / "args.txt").split()
        expected = ["-RenderOffScreen", "-quality-level=Low", f"-carla-rpc-port={closed_port}", "-nosound"]
        assert args == [*expected, "-graphicsadapter=1"]
        child = int(wait_for(root / "child.pid"))
        other_child = int(wait_for(other_root / "child.pid"))
        launcher_pid = server.pid
        assert server.alive() and alive(child)
        server.stop(grace_s=5.0)
        assert not server.alive() and not alive(launcher_pid) and not alive(child)
        assert other.poll() is None and alive(other_child)  # never another CARLA process
        server.stop()  # idempotent
    finally:
        os.killpg(other.pid, signal.SIGKILL)
        other.wait()


@pytest.mark.skipif(sys.platform == "win32", reason="process groups are POSIX")
def test_a_server_that_never_answers_is_stopped_after_the_startup_timeout(tmp_path, closed_port):
    root = make_root(tmp_path)
    server = CarlaServer(root, closed_port, log_path=tmp_path / "carla.log")
    server.start()
    child = int(wait_for(root / "child.pid"))
    started = time.monotonic()
    with pytest.raises(UserError, match=rf"did not answer on port {closed_port} within 1.5 s .*carla.log"):
        server.wait_until_ready("127.0.0.1", 1.5)
    assert time.monotonic() - started < 20.0
    assert not server.alive() and not alive(child)


def test_a_server_that_exits_early_names_its_code_and_log(tmp_path, closed_port):
    root = make_root(tmp_path, "#!/bin/bash\necho 'no GPU found' >&2\nexit 3\n")
    server = CarlaServer(root, closed_port, log_path=tmp_path / "carla.log")
    server.start()
    with pytest.raises(UserError, match=r"exited with code 3 before answering: see its log .*carla.log"):
        server.wait_until_ready("127.0.0.1", 30.0)
    assert "no GPU found" in (tmp_path / "carla.log").read_text()


def test_a_taken_port_is_refused_before_starting(tmp_path):
    root = make_root(tmp_path)
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        port = listener.getsockname()[1]
        server = CarlaServer(root, port)
        with pytest.raises(UserError, match=f"port {port} on 127.0.0.1 is already in use"):
            server.start()
    assert server.pid is None and not (root / "args.txt").exists()


def test_carla_root_comes_from_the_config_or_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("CARLA_ROOT", str(tmp_path / "env-root"))
    assert carla_root(None) == tmp_path / "env-root"
    assert carla_root(str(tmp_path / "cfg")) == tmp_path / "cfg"
    monkeypatch.delenv("CARLA_ROOT")
    assert carla_root(None) is None
    with pytest.raises(UserError, match="is not a folder"):
        find_launcher(tmp_path / "missing")
    with pytest.raises(UserError, match="has no server launcher"):
        find_launcher(tmp_path)


def test_check_world_with_a_launchable_root_needs_no_running_server(tmp_path, closed_port):
    from vlmrl.worlds import check_world

    root = make_root(tmp_path)
    config = CarlaConfig.model_validate({"port": closed_port, "carla_root": str(root)})
    check_world("carla", config, n_envs=3)  # servers will be started on the three ports
    broken = CarlaConfig.model_validate({"port": closed_port, "carla_root": str(tmp_path / "nowhere")})
    with pytest.raises(UserError, match="is not a folder"):
        check_world("carla", broken)


# ------------------------------------------------------------------------- reconnect policy


class Lost(Exception):
    pass


def test_with_reconnects_retries_the_operation_after_a_successful_reconnect():
    from vlmrl.carla.world import with_reconnects

    calls, reconnects = [], []

    def operation():
        calls.append(1)
        if len(calls) < 3:
            raise RuntimeError(f"time-out {len(calls)}")
        return "snapshot"

    result = with_reconnects(operation, lambda cause, n: reconnects.append((str(cause), n)), 3, Lost)
    assert result == "snapshot" and len(calls) == 3
    assert reconnects == [("time-out 1", 1), ("time-out 2", 2)]


def test_with_reconnects_gives_up_after_the_bounded_attempts_with_the_last_cause():
    from vlmrl.carla.world import with_reconnects

    attempts = []

    def reconnect(cause, n):
        attempts.append(n)
        raise RuntimeError(f"server still down ({n})")

    def lost(cause, n):
        return Lost(f"{cause}; {n} attempts")

    with pytest.raises(Lost, match=r"server still down \(3\); 3 attempts"):
        with_reconnects(lambda: (_ for _ in ()).throw(RuntimeError("tick timed out")), reconnect, 3, lost)
    assert attempts == [1, 2, 3]
    with pytest.raises(Lost, match="tick timed out; 0 attempts"):
        with_reconnects(lambda: (_ for _ in ()).throw(RuntimeError("tick timed out")), reconnect, 0, lost)
    with pytest.raises(ValueError):  # not a server failure: no reconnect
        with_reconnects(lambda: int("x"), reconnect, 3, lost)
    assert attempts == [1, 2, 3]


@pytest.mark.skipif(sys.platform == "win32", reason="process groups are POSIX")
def test_a_world_whose_started_server_never_answers_fails_in_one_line_and_stops_it(tmp_path, closed_port):
    from vlmrl.carla import CarlaWorld

    root = make_root(tmp_path)
    config = CarlaConfig.model_validate(
        {"port": closed_port, "carla_root": str(root), "startup_timeout_s": 1.5, "server_args": ["-fps=15"]}
    )
    with pytest.raises(UserError, match=f"did not answer on port {closed_port}") as caught:
        CarlaWorld("grid_small", config)
    assert len(str(caught.value).splitlines()) == 1
    assert wait_for(root / "args.txt").endswith("-fps=15")
    assert not alive(int(wait_for(root / "child.pid")))


def test_a_world_on_an_unknown_map_fails_before_connecting(closed_port):
    from vlmrl.carla import CarlaWorld

    config = CarlaConfig.model_validate({"port": closed_port, "launch": "never"})
    started = time.monotonic()
    with pytest.raises(UserError, match="unknown map 'no_such_town'"):
        CarlaWorld("no_such_town", config)
    assert time.monotonic() - started < 0.5  # no connection attempt (that would wait timeout_s)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--port", "0"], "--port must be a TCP port in 1..65535, got 0"),
        (["--n-envs", "0"], "--n-envs must be at least 1, got 0"),
        (["--port", "65000"], "exceed 65535"),
    ],
)
def test_doctor_rejects_bad_arguments_in_one_line(argv, message, capsys):
    assert main(["doctor", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
