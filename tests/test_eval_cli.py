"""`vlmrl eval` refuses bad input before doing any work: one line, exit code 2, nothing written."""

from __future__ import annotations

import time
from pathlib import Path

import gymnasium
import pytest
from stable_baselines3 import SAC

from vlmrl.cli import main
from vlmrl.config import dump_config, load_config


@pytest.fixture(scope="module")
def fake_runs(tmp_path_factory) -> Path:
    """Run folders that cannot be evaluated, each for its own reason (real configs, real SB3 files)."""
    root = tmp_path_factory.mktemp("runs")
    config = dump_config(load_config("chen_sac"))
    pendulum = SAC("MlpPolicy", gymnasium.make("Pendulum-v1"), buffer_size=10, device="cpu")
    for name in ("corrupt", "other_space", "wrong_algo", "stale_config", "no_checkpoint"):
        (root / name).mkdir()
        (root / name / "config.yaml").write_text(config)
        if name != "no_checkpoint":
            (root / name / "last").mkdir()
    (root / "corrupt" / "last" / "model.zip").write_bytes(b"PK\x03\x04 truncated")
    pendulum.save(root / "other_space" / "last" / "model.zip")
    pendulum.save(root / "wrong_algo" / "last" / "model.zip")
    (root / "wrong_algo" / "config.yaml").write_text(dump_config(load_config("tirl_ppo")))
    pendulum.save(root / "stale_config" / "last" / "model.zip")
    (root / "stale_config" / "config.yaml").write_text(config + "retired_key: 1\n")
    (root / "not_a_run").mkdir()
    (root / "a_file.txt").write_text("not a folder")
    (root / "done").mkdir()
    (root / "done" / "eval.json").write_text("{}")
    (root / "videos").mkdir()
    (root / "videos" / "grid_small_regular_seed0_route0_rep0.mp4").write_bytes(b"a user's video")
    return root


NO_OUT = "(no --out)"
REGULAR_ROUTE_0 = ["--traffic", "regular", "--only-routes", "0"]
CASES = [
    (["--policy", "wizard"], "unknown policy 'wizard'"),
    (["--policy", "autopilot", "--maps", "no_such_town"], "no_such_town"),
    (["--policy", "autopilot", "--traffic", "empty,rush"], "unknown traffic density 'rush'"),
    (["--policy", "autopilot", "--traffic", ","], "--traffic ',' names no density"),
    (["--policy", "autopilot", "--episodes-per-route", "0"], "--episodes-per-route must be at least 1"),
    (["--policy", "autopilot", "--jobs", "0"], "--jobs must be at least 1"),
    (["--policy", "autopilot", "--seeds", "-1"], "seeds must be >= 0"),
    (["--policy", "autopilot", "--routes", "train"], "unknown route split 'train'"),
    (["--policy", "autopilot", "--only-routes", "10"], "route index 10 out of range"),
    (["--policy", "autopilot", "--max-steps", "0"], "--max-steps must be at least 1"),
    (["--policy", "autopilot", "--traffic", "dense", "dense"], "lists a value twice"),
    ([], "nothing to evaluate"),
    (["RUNS/corrupt", "--policy", "random"], "not both"),
    (["--policy", "random", "--checkpoint", "last"], "give the run folder too"),
    (["RUNS/missing"], "not found"),
    (["RUNS/not_a_run"], "is not a run folder"),
    (["RUNS/corrupt"], "not a valid zip file"),
    (["RUNS/other_space"], "was trained for observation space"),
    (["RUNS/wrong_algo"], "could not be loaded as PPO"),
    (["RUNS/stale_config"], "no longer validates: config"),
    (["RUNS/no_checkpoint"], "never saved a checkpoint"),
    (["RUNS/corrupt", "--checkpoint", "best"], "training with validation did not record a best"),
    (["RUNS/corrupt", "--checkpoint", "77"], "no checkpoint at step 77: its steps are none"),
    (["RUNS/corrupt", "--checkpoint", "first"], "use best, last or a step"),
    (["RUNS/other_space/last/model.zip", "--checkpoint", "last"], "is a file: drop it"),
    (["RUNS/other_space/last/model.zip", NO_OUT], "--out is required"),
    (["--policy", "autopilot", "--out", "RUNS/a_file.txt"], "is a file: give a folder"),
    (["--policy", "autopilot", "--out", "RUNS/a_file.txt/sub"], "is a file, not a folder"),
    (["--policy", "autopilot", "--out", "RUNS/done"], "exists: pass --force"),
    (["--policy", "random", *REGULAR_ROUTE_0, "--video-failures", "RUNS/videos"], "exists: pass --force"),
    (["--policy", "random", "--video-failures", "RUNS/a_file.txt"], "is a file: give a folder"),
    (["--policy", "random", "--out", "RUNS/new", "--video-failures", "RUNS/new"], "is the --out folder"),
]


@pytest.mark.parametrize(("argv", "expected"), CASES)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(fake_runs, tmp_path, capsys, argv, expected):
    out = tmp_path / "out"
    argv = [str(fake_runs / a[5:]) if a.startswith("RUNS/") else a for a in argv]
    if NO_OUT in argv:
        argv.remove(NO_OUT)
    elif "--out" not in argv:
        argv += ["--out", str(out)]
    before = sorted(p.relative_to(fake_runs) for p in fake_runs.rglob("*"))
    started = time.perf_counter()
    assert main(["eval", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vlmrl: error:") and expected in err and "\n" not in err, err
    assert not out.exists()
    assert sorted(p.relative_to(fake_runs) for p in fake_runs.rglob("*")) == before
    assert (fake_runs / "done" / "eval.json").read_text() == "{}"
    assert (
        fake_runs / "videos" / "grid_small_regular_seed0_route0_rep0.mp4"
    ).read_bytes() == b"a user's video"
    assert time.perf_counter() - started < 30
