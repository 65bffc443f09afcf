"""`vlmrl vlm score` (the prompt workbench) and `vlmrl bench encoder` on the tiny random-init model."""

import json

import imageio.v3 as iio
import numpy as np
import pytest

from vlmrl.cli import main
from vlmrl.rewards import REGISTRY
from vlmrl.vlm.open_clip_backend import OpenClipEncoder


@pytest.fixture(scope="module")
def tiny_folder(tmp_path_factory):
    encoder = OpenClipEncoder.random_init(seed=0, device="cpu", precision="fp32")
    return encoder.save_folder(tmp_path_factory.mktemp("tiny") / "model")


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    """Six frames of a red car closing in on a blue one, in a folder, plus one odd-sized frame."""
    folder = tmp_path_factory.mktemp("frames")
    for step in range(6):
        frame = np.full((96, 64, 3), 70, dtype=np.uint8)
        frame[8 + 12 * step : 20 + 12 * step, 26:38] = (220, 30, 30)
        frame[80:92, 26:38] = (30, 30, 220)
        iio.imwrite(folder / f"step_{step:02d}.png", frame)
    odd = folder.parent / "odd.png"
    iio.imwrite(odd, np.zeros((40, 100), dtype=np.uint8))  # grey, another size
    return folder, odd


def test_score_json_and_plot(tiny_folder, sequence, tmp_path, capsys):
    folder, odd = sequence
    plot = tmp_path / "scores.png"
    args = ["vlm", "score", "--model", str(tiny_folder), str(folder), str(odd), "--json", "--plot", str(plot)]
    assert (
        main([*args, "--pos", "an empty road", "--neg", "a crash", "--theta-min", "-0.5", "--device", "cpu"])
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert (result["positive"], result["negative"], result["theta_min"]) == ("an empty road", "a crash", -0.5)
    rows = result["images"]
    assert [r["image"].rsplit("/", 1)[-1] for r in rows] == [f"step_{i:02d}.png" for i in range(6)] + [
        "odd.png"
    ]
    for r in rows:
        assert r["clg"] == pytest.approx(0.5 * r["sim_pos"] - 0.5 * r["sim_neg"])
        expected = (np.clip(r["clg"], -0.5, 0.1) + 0.5) / 0.6  # theta_max from vlm_rl
        assert r["normalised"] == pytest.approx(expected)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and plot.stat().st_size > 10_000


def test_score_takes_model_goals_and_window_from_the_config(tiny_folder, sequence, tmp_path, capsys):
    folder, _ = sequence
    config = tmp_path / "mine.yaml"
    config.write_text(
        f"vlm: {{model: {tiny_folder}, positive_goal: an empty road, device: cpu}}\n"
        "reward: {method: vlm_rl, params: {alpha: 0.7, theta_min: -0.3, theta_max: 0.05}}\n"
    )
    assert main(["vlm", "score", str(folder), "--config", str(config), "--theta-max", "0.2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["positive"] == "an empty road" and result["alpha"] == 0.7
    assert (result["theta_min"], result["theta_max"]) == (-0.3, 0.2)  # the flag wins over the config
    for r in result["images"]:
        assert r["clg"] == pytest.approx(0.7 * r["sim_pos"] - 0.3 * r["sim_neg"])


def test_score_table(tiny_folder, sequence, capsys):
    folder, _ = sequence
    assert main(["vlm", "score", "--model", str(tiny_folder), str(folder), "--device", "cpu"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["image", "sim_pos", "sim_neg", "clg", "norm"] and len(lines) == 7


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--alpha", "2"], "--alpha 2.0: must lie in [0, 1]"),
        (["--theta-min", "0.1", "--theta-max", "0.05"], "--theta-min 0.1 must be below --theta-max 0.05"),
        (["--config", "chen_sac"], "config chen_sac: its reward 'chen' has no CLG score"),
        (["--config", "no_such_config"], "unknown config 'no_such_config'"),
        (["/no/such/image.png"], "image /no/such/image.png not found"),
    ],
)
def test_score_bad_input_is_one_line(tiny_folder, sequence, capsys, extra, message):
    folder, _ = sequence
    assert main(["vlm", "score", "--model", str(tiny_folder), str(folder), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_bench_encoder_json(capsys):
    args = [
        "bench",
        "encoder",
        "--model",
        "vlmrl-tiny-test",
        "--random-init",
        "--batch",
        "8",
        "--batches",
        "2",
    ]
    assert main([*args, "--frame", "48x64", "--device", "cpu", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["model"] == "vlmrl-tiny-test (random init)" and result["batch"] == 8
    assert result["images_per_s"] > 0 and result["ms_per_batch"] > 0 and result["frame"] == [48, 64]
    assert result["scoring_batch"] == 256 and result["scoring_target_ms"] == 1.0
    scoring = result["scoring_ms"]
    assert result["scoring_within_target"] is (scoring["vlm_rl"] < result["scoring_target_ms"])
    assert set(scoring["per_method"]) == set(REGISTRY)
    assert all(ms > 0 for ms in scoring["per_method"].values())
    assert scoring["vlm_rl"] == scoring["per_method"]["vlm_rl"]
    assert scoring["max_over_methods"] == max(scoring["per_method"].values())
