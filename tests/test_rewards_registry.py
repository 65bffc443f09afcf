"""The registry: every method of the paper's tables, typed params with one-line errors, config and CLI."""

import json
import re

import pytest

from vlmrl.cli import main
from vlmrl.config import load_config
from vlmrl.core.errors import UserError
from vlmrl.rewards import REGISTRY, create_reward_method, reward_method_from_config

# Rows of the paper's Table 1 (training comparison) and Table 3 (goal ablations); the suffix is the algorithm.
TABLE_1 = [
    "TIRL-SAC", "TIRL-PPO", "Chen-SAC", "ASAP-RL-PPO", "ChatScene-SAC", "ChatScene-PPO", "Revolve",
    "Revolve-auto", "VLM-SR", "RoboCLIP", "VLM-RM", "LORD", "LORD-Speed", "VLM-RL",
]  # fmt: skip
TABLE_3 = ["VLM-RL-neg", "VLM-RL-pos"]
VLM_METHODS = {"VLM-SR", "RoboCLIP", "VLM-RM", "LORD", "LORD-Speed", "VLM-RL", "VLM-RL-neg", "VLM-RL-pos"}


def reward_label(row: str) -> str:
    for algorithm in ("-SAC", "-PPO"):
        row = row.removesuffix(algorithm)
    return row


def test_registry_holds_every_method_of_table_1_and_the_ablations():
    by_paper_name = {cls.paper_name: cls for cls in REGISTRY.values()}
    for row in TABLE_1 + TABLE_3:
        label = reward_label(row)
        assert label in by_paper_name, f"{row} has no registered reward"
        assert by_paper_name[label].needs_vlm == (label in VLM_METHODS), row
    assert "reward_fn5" in REGISTRY


def test_every_method_has_a_one_line_description_and_default_params():
    for name, cls in REGISTRY.items():
        assert cls.name == name and cls.description and "\n" not in cls.description
        assert create_reward_method(name).params == cls.Params()


def test_descriptions_name_parameters_instead_of_writing_their_default_values():
    """Configs override the defaults (vlm_sr sets threshold 0.18): a description must not print them."""
    for name, cls in REGISTRY.items():
        numbers = {float(n) for n in re.findall(r"\d+(?:\.\d+)?", cls.description)}
        defaults = {
            abs(value) for value in cls.Params().model_dump().values() if isinstance(value, float) and value
        }
        written = numbers & (defaults - {1.0})  # 1 is part of formulas (1 - sim, [-1, 1])
        assert not written, f"{name}: description writes default values {sorted(written)}"


@pytest.mark.parametrize(
    ("name", "params", "message"),
    [
        ("vlm-rl", {}, "unknown reward method 'vlm-rl'"),
        ("vlm_rl", {"rho2": 1}, "unknown param 'rho2'"),
        ("vlm_rl", {"alpha": 1.5}, "param 'alpha'"),
        ("vlm_rl", {"theta_min": 0.01}, "theta_min (0.01) must be below theta_max"),
        ("chen", {"max_speed_ms": -1}, "param 'max_speed_ms'"),
        ("lord", {"target_prompt": "x"}, "unknown param 'target_prompt'"),
        ("vlm_rl", {"terminal_penalty": float("nan")}, "param 'terminal_penalty': input should be a finite"),
        ("chen", {"collision_weight": float("inf")}, "param 'collision_weight': input should be a finite"),
    ],
)
def test_bad_method_or_param_is_a_one_line_user_error(name, params, message):
    with pytest.raises(UserError) as info:
        create_reward_method(name, params)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_params_override_defaults():
    method = create_reward_method("vlm_rl", {"alpha": 0.7, "theta_min": -0.03, "v_max_kmh": 30})
    assert (method.params.alpha, method.params.theta_min, method.params.v_max_kmh) == (0.7, -0.03, 30.0)


def test_config_selects_a_method_and_its_vlm_goals_fill_the_clg_prompts():
    config = load_config(None, ["vlm.positive_goal=an empty road", "reward.params={alpha: 0.6}"])
    method = reward_method_from_config(config)
    assert method.name == "vlm_rl" and method.params.alpha == 0.6
    assert method.prompts()["positive"] == "an empty road"
    explicit = load_config(None, ["reward.method=lord", "reward.params={negative_goal: a crash}"])
    assert reward_method_from_config(explicit).prompts() == {"negative": "a crash"}
    with pytest.raises(UserError, match="unknown param 'speed'"):
        reward_method_from_config(load_config(None, ["reward.method=chen", "reward.params={speed: 3}"]))


def test_rewards_list_json(capsys):
    assert main(["rewards", "list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == list(REGISTRY)
    by_name = {r["name"]: r for r in rows}
    assert by_name["vlm_rl"]["needs_vlm"] is True and by_name["chen"]["needs_vlm"] is False
    assert by_name["vlm_rm"]["prompts"] == {"target": "A car is driving safely", "baseline": "A car"}
    assert [r["description"] for r in rows] == [cls.description for cls in REGISTRY.values()]
    assert by_name["vlm_sr"]["params"] == {
        "terminal_penalty": 0.0,
        "target_prompt": "A car is driving safely",
        "threshold": 0.32,
        "reward_success": 1.0,
        "reward_failure": -1.0,
    }


def test_rewards_list_table(capsys):
    """One block per method: name, vlm, the wrapped description, then its numeric defaults."""
    assert main(["rewards", "list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["name", "vlm", "description"]
    starts = [i for i, line in enumerate(lines) if line and not line[0].isspace()][1:]
    assert [lines[i].split()[0] for i in starts] == list(REGISTRY)
    blocks = {
        name: lines[i:j] for name, i, j in zip(REGISTRY, starts, [*starts[1:], len(lines)], strict=True)
    }
    vlm_sr = " ".join(" ".join(blocks["vlm_sr"]).split())
    assert vlm_sr.startswith("vlm_sr yes binary success reward")
    assert "defaults: terminal_penalty=0, threshold=0.32, reward_success=1, reward_failure=-1" in vlm_sr
    assert "theta_min=-0.015, theta_max=0" in " ".join(" ".join(blocks["vlm_rl"]).split())
    assert blocks["chen"][0].split()[1] == "no" and max(len(line) for line in lines) <= 110
