"""`vlmrl vlm calibrate`: the VLM-RL window from the medians of collision and close-traffic rollout frames."""

import json
import shlex

import numpy as np
import pytest

import vlmrl.vlm
from vlmrl.cli import main
from vlmrl.config import load_config
from vlmrl.core.vocabulary import NEGATIVE_GOAL, POSITIVE_GOAL
from vlmrl.rewards import reward_method_from_config
from vlmrl.sandbox import calibrate as calibrate_module
from vlmrl.sandbox.evaluate import Rollouts

SMALL = ["vlm", "calibrate", "--model", "vlmrl-sandbox", "--map", "grid_small", "--rollouts", "4"]
SMALL += ["--seed", "1", "--device", "cpu"]


def _sets(words: list[str]) -> list[str]:
    """The KEY=VALUE of each `--set KEY=VALUE` in a list of shell words."""
    assert words[::2] == ["--set"] * (len(words) // 2) and len(words) % 2 == 0
    return words[1::2]


def test_json_window_is_the_two_medians(capsys):
    assert main([*SMALL, "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert (result["model"], result["map"], result["rollouts"], result["alpha"]) == (
        "vlmrl-sandbox",
        "grid_small",
        4,
        0.5,
    )
    assert result["frames"]["collision"] == 4 and result["frames"]["close_traffic"] > 0
    (pair,) = result["pairs"]
    assert (pair["positive"], pair["negative"]) == (POSITIVE_GOAL, NEGATIVE_GOAL)
    scores = {kind: np.array(s) for kind, s in pair["scores"].items()}
    assert {kind: len(s) for kind, s in scores.items()} == {k: n for k, n in result["frames"].items() if n}
    theta_min, theta_max = pair["window"]["theta_min"], pair["window"]["theta_max"]
    assert theta_min < theta_max
    assert theta_min == pytest.approx(np.median(scores["collision"]), abs=1e-9)
    assert theta_min == pair["medians"]["collision"]
    assert theta_max == pytest.approx(np.median(scores["close_traffic"]), abs=1e-9)
    for kind in ("close_traffic", "imminent", "last_second"):
        share = pair["fractions"][kind]
        assert share["below_theta_min"] == pytest.approx(np.mean(scores[kind] < theta_min))
        assert share["above_theta_max"] == pytest.approx(np.mean(scores[kind] > theta_max))
    normalised = (np.clip(scores["imminent"], theta_min, theta_max) - theta_min) / (theta_max - theta_min)
    assert pair["median_normalised"]["imminent"] == pytest.approx(np.median(normalised))
    assert len(scores["last_second"]) >= len(scores["imminent"])  # the last 15 steps hold the last 3
    # The printed overrides load into a valid config whose reward carries the window.
    sets = _sets(shlex.split(pair["config"]["command_line"]))
    assert sets == pair["config"]["sets"]
    for base in (None, "vlm_rl"):
        params = reward_method_from_config(load_config(base, sets)).params
        assert params.theta_min == pytest.approx(theta_min, abs=5e-4)
        assert params.theta_max == pytest.approx(theta_max, abs=5e-4)
    assert (
        pair["config"]["yaml"] == f"params: {{theta_min: {params.theta_min}, theta_max: {params.theta_max}}}"
    )


def test_text_output_and_a_pair_that_cannot_separate(tmp_path, capsys):
    goals = tmp_path / "goals.json"
    swapped = {"name": "swapped", "positive": NEGATIVE_GOAL, "negative": POSITIVE_GOAL}
    goals.write_text(
        json.dumps([{"name": "paper", "positive": POSITIVE_GOAL, "negative": NEGATIVE_GOAL}, swapped])
    )
    assert main([*SMALL, "--goals", str(goals)]) == 2
    out, err = capsys.readouterr()
    assert "pair 'paper'" in out and "pair 'swapped'" not in out
    assert "median CLG      collision" in out and "imminent" in out and "close traffic" in out
    (set_line,) = [line for line in out.splitlines() if line.startswith("  --set ")]
    (yaml_line,) = [line for line in out.splitlines() if line.startswith("  YAML (reward:)")]
    config = load_config("vlm_rl", _sets(shlex.split(set_line.removeprefix("  --set "))))
    params = reward_method_from_config(config).params
    assert params.theta_min < params.theta_max
    assert yaml_line.endswith(f"params: {{theta_min: {params.theta_min}, theta_max: {params.theta_max}}}")
    error = err.splitlines()[-1]  # after the progress bar
    assert (
        error.startswith("vlmrl: error: the model cannot separate")
        and "vlmrl: error" not in err[: -len(error)]
    )
    assert "'swapped'" in error and "'paper'" not in error


class _StubEncoder:
    """Unit 2-d embeddings at an angle set by a frame's red channel; goals at 0 (positive) and 90 degrees."""

    name = "stub"

    def encode_images(self, frames):
        angle = np.asarray(frames)[..., 0].mean(axis=(1, 2)) / 255 * np.pi / 2
        return np.stack([np.cos(angle), np.sin(angle)], axis=1).astype(np.float32)

    def encode_text(self, texts):
        return np.eye(2, dtype=np.float32)[: len(texts)]


def _frames(**red: int) -> dict[str, np.ndarray]:
    kinds = ("collision", "imminent", "last_second", "clear", "safe_traffic", "close_traffic")
    return {k: np.full((3 if k in red else 0, 4, 4, 3), red.get(k, 0), np.uint8) for k in kinds}


@pytest.mark.parametrize(
    ("frames", "message"),
    [
        (
            _frames(collision=10, imminent=20, close_traffic=200),
            "cannot separate collisions from close traffic",
        ),
        (_frames(collision=200, imminent=150), "no close-traffic frame in 10 episodes"),
        (_frames(close_traffic=10), "no vehicle collision in 10 episodes"),
    ],
)
def test_empty_window_or_missing_frames_is_one_line(frames, message, monkeypatch, capsys):
    monkeypatch.setattr(vlmrl.vlm, "load_encoder", lambda *a, **k: _StubEncoder())
    monkeypatch.setattr(calibrate_module, "rollout_frames", lambda *a, **k: Rollouts(frames, np.zeros(0)))
    argv = ["vlm", "calibrate", "--model", "stub", "--rollouts", "2"]
    assert main(argv) == 2 and main([*argv, "--json"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 2 and err.splitlines()[0] == err.splitlines()[1]
    assert message in err


def test_stub_window_is_exact(monkeypatch, capsys):
    monkeypatch.setattr(vlmrl.vlm, "load_encoder", lambda *a, **k: _StubEncoder())
    frames = _frames(collision=200, imminent=150, close_traffic=10, clear=0)
    monkeypatch.setattr(calibrate_module, "rollout_frames", lambda *a, **k: Rollouts(frames, np.zeros(0)))
    assert main(["vlm", "calibrate", "--model", "stub", "--json"]) == 0
    (pair,) = json.loads(capsys.readouterr().out)["pairs"]
    angle = np.array([200, 10]) / 255 * np.pi / 2
    expected = 0.5 * (np.cos(angle) - np.sin(angle))  # alpha sim(pos) - (1 - alpha) sim(neg)
    assert [pair["window"]["theta_min"], pair["window"]["theta_max"]] == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize(("method", "alpha"), [("vlm_rl_pos", 1.0), ("vlm_rl_neg", 0.0)])
def test_ablation_window_is_on_its_own_score(method, alpha, monkeypatch, capsys):
    """`--method vlm_rl_pos` windows sim(pos) alone, `vlm_rl_neg` -sim(neg) alone (their configs' scores)."""
    monkeypatch.setattr(vlmrl.vlm, "load_encoder", lambda *a, **k: _StubEncoder())
    frames = _frames(collision=200, imminent=150, close_traffic=10, clear=0)
    monkeypatch.setattr(calibrate_module, "rollout_frames", lambda *a, **k: Rollouts(frames, np.zeros(0)))
    assert main(["vlm", "calibrate", "--model", "stub", "--method", method, "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert (result["method"], result["alpha"]) == (method, alpha)
    angle = np.array([200, 10]) / 255 * np.pi / 2
    expected = np.cos(angle) if alpha == 1 else -np.sin(angle)
    (pair,) = result["pairs"]
    assert [pair["window"]["theta_min"], pair["window"]["theta_max"]] == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize(
    ("extra", "goals", "message"),
    [
        (["--map", "nowhere"], None, "unknown map 'nowhere'"),
        (["--rollouts", "0"], None, "--rollouts must be at least 1"),
        (["--rollouts", "-3"], None, "--rollouts must be at least 1"),
        (["--method", "vlm_rm"], None, "--method must be one of vlm_rl, vlm_rl_pos, vlm_rl_neg"),
        (["--goals", "/nonexistent/goals.json"], None, "not found"),
        ([], "{not json", "is not valid JSON"),
        ([], [{"name": "blank", "positive": "   ", "negative": "a crash"}], "the positive goal is empty"),
        ([], [{"name": "x", "positive": "clear road", "negative": ""}], "the negative goal is empty"),
        (["--model", "ViT-B-32/laion2b_s34b_b79k"], None, "weights for ViT-B-32/laion2b_s34b_b79k not found"),
    ],
)
def test_bad_input_is_one_line_before_collecting(extra, goals, message, tmp_path, monkeypatch, capsys):
    def no_rollouts(*args, **kwargs):
        raise AssertionError("collected frames before checking the input")

    monkeypatch.setattr(calibrate_module, "rollout_frames", no_rollouts)
    argv = ["vlm", "calibrate", "--model", "vlmrl-sandbox", "--device", "cpu"]
    if goals is not None:
        path = tmp_path / "goals.json"
        path.write_text(goals if isinstance(goals, str) else json.dumps(goals))
        argv += ["--goals", str(path)]
    assert main(argv + extra) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("vlmrl: error: ") and message in err


def test_rollouts_must_be_a_number(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["vlm", "calibrate", "--model", "vlmrl-sandbox", "--rollouts", "many"])
    assert exit_info.value.code == 2 and "--rollouts: invalid int value" in capsys.readouterr().err
