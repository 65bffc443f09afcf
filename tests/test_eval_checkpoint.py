"""A checkpoint round trip: train a tiny Chen-SAC run for 300 steps, evaluate it on two routes through
`vlmrl eval`, by run folder, step and file; the same checkpoint gives the same eval.json in one process
or two, eval.json records the checkpoint's sha256 and the run's config, and is never overwritten
without --force."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from vlmrl.cli import main

TINY_SAC = [
    "algo.sac.learning_starts=100",
    "algo.sac.train_freq=16",
    "algo.sac.gradient_steps=2",
    "algo.sac.batch_size=16",
    "algo.sac.buffer_size=1000",
    "algo.net_arch=[32,32]",
    "algo.features_dim=32",
    "algo.cnn_channels=[4,8,8,8,8,8]",
    "train.checkpoint_every=150",
    "train.log_every=100",
    "train.labeller_queue=64",
]
TWO_ROUTES = ["--traffic", "regular", "--only-routes", "2", "5", "--max-steps", "120", "--no-progress"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "chen"
    argv = ["train", "--config", "chen_sac", "--steps", "300", "--run-dir", str(run), "--no-progress"]
    for item in TINY_SAC:
        argv += ["--set", item]
    assert main(argv) == 0
    return run


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_trained_checkpoint_round_trips_through_eval(run_dir, tmp_path, capsys):
    assert main(["eval", str(run_dir), *TWO_ROUTES, "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    written = run_dir / "eval" / "eval.json"  # the default --out of a run folder
    assert printed["eval_json"] == str(written) and printed["timing"]["episodes"] == 2
    document = json.loads(written.read_text())
    model = (run_dir / "last" / "model.zip").resolve()
    assert document["policy"]["checkpoint"] == {
        "path": str(model),
        "sha256": sha256(model),
        "which": "last",
        "run_dir": str(run_dir.resolve()),
        "algo": "sac",
    }
    assert document["config"]["name"] == "chen_sac" and document["config"]["algo"]["net_arch"] == [32, 32]
    assert [r["route_index"] for r in document["records"]] == [2, 5]
    assert all(0 < r["steps"] <= 120 for r in document["records"])
    assert printed["summary"] == document["summary"]

    assert main(["eval", str(run_dir), *TWO_ROUTES, "--jobs", "2", "--out", str(tmp_path / "two")]) == 0
    assert (tmp_path / "two" / "eval.json").read_bytes() == written.read_bytes()

    assert main(["eval", str(run_dir), *TWO_ROUTES]) == 2  # eval.json exists: not overwritten
    assert "--force" in capsys.readouterr().err
    assert main(["eval", str(run_dir), *TWO_ROUTES, "--force"]) == 0
    assert written.read_bytes() == (tmp_path / "two" / "eval.json").read_bytes()


def test_a_step_checkpoint_by_step_or_by_file(run_dir, tmp_path):
    step_file = run_dir / "checkpoints" / "model_150_steps.zip"
    assert main(["eval", str(run_dir), "--checkpoint", "150", *TWO_ROUTES, "--out", str(tmp_path / "a")]) == 0
    assert main(["eval", str(step_file), *TWO_ROUTES, "--out", str(tmp_path / "b")]) == 0
    by_step = (tmp_path / "a" / "eval.json").read_bytes()
    assert by_step == (tmp_path / "b" / "eval.json").read_bytes()
    checkpoint = json.loads(by_step)["policy"]["checkpoint"]
    assert checkpoint["which"] == "step 150" and checkpoint["sha256"] == sha256(step_file)
