"""Evaluation and validation on CARLA connect where the run's `carla` config says, without a server: real
EvalSettings, EpisodeRunner, validator and `vlmrl eval` against local ports nothing listens on, so the
one-line error names the port each of them tried."""

from __future__ import annotations

import time
from pathlib import Path

import gymnasium
import pytest
from stable_baselines3 import SAC
from test_carla_client import closed_port as closed_port  # the fixture: a port nothing listens on

from vlmrl.cli import main
from vlmrl.config import CarlaConfig, dump_config, load_config
from vlmrl.core.errors import UserError
from vlmrl.eval.protocol import EvalSettings, PolicySpec, map_routes, plan_tasks, run_tasks
from vlmrl.eval.validation import validation_settings, validator
from vlmrl.rl.training import check_runnable

pytest.importorskip("carla", reason="the carla client library is not installed")

OFFLINE = ["carla.launch=never", "carla.timeout_s=1"]  # no server started, and a quick failure


def carla_config(port: int, *sets: str):
    """chen_sac on CARLA with its first server on `port`; nothing is started."""
    return load_config("chen_sac", ["env.world=carla", f"carla.port={port}", *OFFLINE, *sets])


def test_eval_connects_to_the_settings_server_and_refuses_jobs(closed_port):
    carla = CarlaConfig.model_validate({"port": closed_port, "launch": "never", "timeout_s": 1.0})
    settings = EvalSettings(
        maps=("grid_small",), traffic=("empty",), route_indices=(0,), world="carla", carla=carla
    )
    settings.check()
    assert settings.to_dict()["carla"]["port"] == closed_port
    assert "carla" not in EvalSettings(maps=("grid_small",)).to_dict()  # simulator eval.json as before
    tasks = plan_tasks(settings, map_routes(settings))
    assert tasks[0].carla == carla
    with pytest.raises(UserError, match=f"no CARLA server answers at 127.0.0.1:{closed_port} "):
        run_tasks(tasks, PolicySpec("autopilot"), progress=False)
    with pytest.raises(UserError, match="CARLA evaluation runs in one process on one server"):
        run_tasks(tasks * 2, PolicySpec("autopilot"), jobs=2, progress=False)


def test_validation_uses_the_server_slot_after_the_training_envs(closed_port):
    for n_envs in (1, 2):
        carla = validation_settings(carla_config(closed_port, f"train.n_envs={n_envs}")).carla
        assert carla is not None and carla.ports is None
        assert (carla.port_for(0), carla.tm_port_for(0)) == (
            closed_port + 10 * n_envs,
            closed_port + 10 * n_envs + 6000,
        )
    explicit = carla_config(closed_port, f"carla.ports=[{closed_port},{closed_port + 3}]")
    assert validation_settings(explicit).carla.port == closed_port + 3
    with pytest.raises(
        UserError, match=r"lists 1 port\(s\) for 1 env\(s\), but validation needs a CARLA server"
    ):
        validation_settings(carla_config(closed_port, f"carla.ports=[{closed_port}]"))
    assert validation_settings(load_config("chen_sac")).carla is None  # the simulator needs no server


def test_the_validator_never_connects_to_a_training_envs_server(closed_port):
    validate = validator(carla_config(closed_port, "train.validation_routes=1"))
    model = SAC("MlpPolicy", gymnasium.make("Pendulum-v1"), buffer_size=10, device="cpu")
    started = time.monotonic()
    with pytest.raises(UserError) as caught:
        validate(model, Path("unused.zip"))  # the env is built (and fails) before the model acts
    message = str(caught.value)
    assert f"127.0.0.1:{closed_port + 10} " in message and f":{closed_port} " not in message
    assert len(message.splitlines()) == 1 and time.monotonic() - started < 10.0


def test_training_checks_the_validation_server_up_front(closed_port):
    with pytest.raises(UserError, match="validation needs a CARLA server of its own"):
        check_runnable(carla_config(closed_port, f"carla.ports=[{closed_port}]"))
    no_validation = carla_config(closed_port, f"carla.ports=[{closed_port}]", "train.validate_every=0")
    with pytest.raises(UserError, match=f"127.0.0.1:{closed_port} "):
        check_runnable(no_validation)


@pytest.fixture
def carla_run(tmp_path, closed_port) -> Path:
    """A run folder trained on CARLA (its saved config, a real SB3 checkpoint) whose servers are closed."""
    run = tmp_path / "run"
    (run / "last").mkdir(parents=True)
    (run / "config.yaml").write_text(dump_config(carla_config(closed_port, "train.n_envs=2")))
    SAC("MlpPolicy", gymnasium.make("Pendulum-v1"), buffer_size=10, device="cpu").save(
        run / "last" / "model.zip"
    )
    return run


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        ([], "no CARLA server answers at 127.0.0.1:PORT "),
        (["--jobs", "2"], "--jobs 2: CARLA evaluation runs"),
    ],
)
def test_eval_of_a_carla_run_uses_its_saved_server(carla_run, closed_port, capsys, extra, expected):
    assert main(["eval", str(carla_run), "--no-progress", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vlmrl: error:") and "\n" not in err, err
    assert expected.replace("PORT", str(closed_port)) in err
    assert not (carla_run / "eval").exists()
