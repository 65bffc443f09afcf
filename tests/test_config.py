"""Config loading: defaults, overrides, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import os

import pytest

from vlmrl.cli import main
from vlmrl.config import apply_override, dump_config, load_config, validate_config
from vlmrl.core.errors import UserError
from vlmrl.vlm.torch_encoder import cpu_supports_bf16


def write(tmp_path, text: str):
    path = tmp_path / "exp.yaml"
    path.write_text(text)
    return path


def test_defaults_and_file_values(tmp_path):
    assert load_config().env.world == "sim"
    cfg = load_config(str(write(tmp_path, "seed: 7\nenv:\n  traffic: dense\n")))
    assert (cfg.seed, cfg.env.traffic, cfg.env.map) == (7, "dense", "grid_small")


def test_set_overrides_nested_keys_with_yaml_scalars(tmp_path):
    cfg = load_config(
        str(write(tmp_path, "env:\n  traffic: dense\n")), ["env.traffic=empty", "carla.port=2010", "seed=3"]
    )
    assert (cfg.env.traffic, cfg.carla.port, cfg.seed) == ("empty", 2010, 3)


@pytest.mark.parametrize(
    ("text", "overrides", "expected"),
    [
        ("env:\n  trafic: dense\n", [], "unknown key 'env.trafic'"),
        ("carla:\n  port: many\n", [], "key 'carla.port'"),
        ("env:\n  traffic: rush\n", [], "key 'env.traffic'"),
        ("", ["carla.port=0"], "key 'carla.port'"),
        ("env: [1, 2\n", [], "not valid YAML"),
        ("- a\n- b\n", [], "expected a mapping"),
    ],
)
def test_bad_config_is_one_line_naming_file_and_key(tmp_path, text, overrides, expected):
    path = write(tmp_path, text)
    with pytest.raises(UserError) as info:
        load_config(str(path), overrides)
    message = str(info.value)
    assert expected in message and str(path) in message and "\n" not in message


@pytest.mark.parametrize(("buffer_size", "n_envs"), [(3000, 1), (10, 2), (11, 3)])
def test_labeller_queue_is_refused_where_sacs_replay_buffer_would_refuse_it(buffer_size, n_envs):
    """The longest queue the config accepts is the longest the built buffer accepts; PPO has no buffer."""
    from vlmrl.envs.spaces import action_space, observation_space
    from vlmrl.rewards import create_reward_method
    from vlmrl.rl.buffers import LabelledReplayBuffer
    from vlmrl.rl.labeller import RewardLabeller

    buffer = LabelledReplayBuffer(
        buffer_size, observation_space((2, 8, 8), 15), action_space(), device="cpu", n_envs=n_envs
    )

    def attaches(queue: int) -> bool:
        labeller = RewardLabeller(create_reward_method("reward_fn5"), capacity=queue)
        try:
            buffer.attach(labeller)
            return True
        except ValueError:
            return False
        finally:
            labeller.close()

    longest = next(queue for queue in range(buffer_size, 0, -1) if attaches(queue))
    sets = [f"algo.sac.buffer_size={buffer_size}", f"train.n_envs={n_envs}"]
    assert load_config(None, [*sets, f"train.labeller_queue={longest}"]).train.labeller_queue == longest
    too_long = [*sets, f"train.labeller_queue={longest + 1}"]
    with pytest.raises(
        UserError, match=rf"^config [^:]+: train.labeller_queue \({longest + 1}\) must be below {longest + 1}"
    ):
        load_config(None, too_long)
    assert load_config(None, [*too_long, "algo.name=ppo"]).algo.name == "ppo"


def test_missing_file_and_unknown_name():
    with pytest.raises(UserError, match="not found"):
        load_config("no/such/file.yaml")
    with pytest.raises(UserError, match="unknown config 'no_such_method'"):
        load_config("no_such_method")


def test_malformed_override():
    with pytest.raises(UserError, match="KEY=VALUE"):
        apply_override({}, "env.traffic")
    with pytest.raises(UserError, match="is a value, not a section"):
        apply_override({"seed": 1}, "seed.x=2")


def test_dump_round_trips():
    import yaml

    cfg = load_config(None, ["env.traffic=dense"])
    assert validate_config(yaml.safe_load(dump_config(cfg))) == cfg


def test_cli_reports_bad_config_with_exit_2(tmp_path, capsys):
    path = write(tmp_path, "env:\n  trafic: dense\n")
    assert main(["doctor", "--config", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vlmrl: error: config") and len(err.splitlines()) == 1


def test_doctor_runs_and_exits_0(capsys):
    assert main(["doctor", "--port", "1"]) == 0
    out = capsys.readouterr().out
    assert "torch" in out and "CARLA server" in out and "not reachable" in out
    native = cpu_supports_bf16()
    assert ("native bf16: the cpu profile trains under bf16" if native else "trains in fp32") in out
    assert main(["doctor", "--port", "1", "--json"]) == 0
    cpu = json.loads(capsys.readouterr().out)["cpu"]
    assert cpu["native_bf16"] is native and cpu["cores"] == os.cpu_count() and cpu["capability"]
    assert cpu["profile_bf16"] is native
    assert cpu["profile_collect_in_worker"] is (cpu["usable_cpus"] >= 2)
    assert ("worker process" if cpu["usable_cpus"] >= 2 else "between its updates") in out
