"""Reliability of training runs (issue 15, classes 4-6 and the fault-injection test), with real files and
real processes: `--resume` on a damaged run folder is one line naming the file, exit 2, every file's
checksum unchanged; `--resume` with nothing left to train is refused the same way; a failed start removes
what it made and nothing else; SIGTERM, to the process or to the process group of a 2-env run,
checkpoints and exits 143 with every transition stored; a folder swap cut by a crash is undone; a
DrivingEnv that has ended refuses to step; and a run killed with SIGKILL at random moments, resumed each
time, ends with every env step in its replay buffer, no step twice in progress.csv and a loadable model."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import straight_road_xodr

from vlmrl.cli import main
from vlmrl.experiment.suites import SMOKE_OVERRIDES
from vlmrl.rl.checkpoints import check_resume, load_policy_model, model_steps
from vlmrl.rl.training import Trainer, resolve_config

# A tiny expert-reward SAC run (no VLM): checkpoints and log rows come every few dozen steps.
TINY_SAC = list(SMOKE_OVERRIDES)
BASE_STEPS = 300


def train_argv(run_dir: Path, steps: int, sets: list[str] = TINY_SAC) -> list[str]:
    argv = [
        "train",
        "--config",
        "chen_sac",
        "--steps",
        str(steps),
        "--run-dir",
        str(run_dir),
        "--no-progress",
    ]
    for item in sets:
        argv += ["--set", item]
    return argv


def resume_argv(run_dir: Path, steps: int | None = None) -> list[str]:
    argv = ["train", "--run-dir", str(run_dir), "--resume", "--no-progress"]
    return argv + (["--steps", str(steps)] if steps is not None else [])


def checksums(folder: Path) -> dict[str, str]:
    """sha256 of every file under `folder`, by relative path (folders listed too, empty ones included)."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
        for p in sorted(folder.rglob("*"))
    }


def logged_steps(run_dir: Path) -> list[int]:
    with open(run_dir / "progress.csv") as handle:
        return [int(float(row["time/total_timesteps"])) for row in csv.DictReader(handle)]


def buffered_steps(run_dir: Path) -> int:
    """Env steps in the last checkpoint's replay buffer: each row holds one transition per env."""
    meta = json.loads((run_dir / "last" / "replay_buffer" / "buffer.json").read_text())
    return meta["rows_added"] * meta["n_envs"]


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vlmrl: error:"), err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture(scope="module")
def base_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished 300-step SAC run; tests damage copies of it."""
    run_dir = tmp_path_factory.mktemp("base") / "run"
    assert main(train_argv(run_dir, BASE_STEPS)) == 0
    return run_dir


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


DAMAGES = {
    "truncated model.zip": (lambda r: _truncate(r / "last" / "model.zip"), "its last/model.zip is damaged"),
    "truncated replay array": (
        lambda r: _truncate(r / "last" / "replay_buffer" / "obs_bev.npy"),
        "its last/replay_buffer/obs_bev.npy is damaged",
    ),
    "truncated thinned next observations": (
        lambda r: _truncate(r / "last" / "replay_buffer" / "next_obs_bev_values.npy"),
        "its last/replay_buffer/next_obs_bev_values.npy is damaged",
    ),
    "missing replay array": (
        lambda r: (r / "last" / "replay_buffer" / "actions.npy").unlink(),
        "its last/replay_buffer/actions.npy is missing",
    ),
    "missing replay buffer": (
        lambda r: shutil.rmtree(r / "last" / "replay_buffer"),
        "its last/replay_buffer/buffer.json is missing",
    ),
    "broken trainer.json": (
        lambda r: (r / "last" / "trainer.json").write_text('{"tracker": {"episodes": 3, '),
        "its last/trainer.json is damaged (JSONDecodeError",
    ),
    "trainer.json of another shape": (
        lambda r: (r / "last" / "trainer.json").write_text('{"clock": {"minutes": 1}}'),
        "its last/trainer.json is damaged (KeyError",
    ),
    "broken config.yaml": (
        lambda r: (r / "config.yaml").write_text("train: [unclosed\n"),
        "its config.yaml is damaged",
    ),
}


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_resume_of_a_damaged_run_names_the_file_and_touches_nothing(base_run, tmp_path, capsys, damage):
    run_dir = tmp_path / "run"
    shutil.copytree(base_run, run_dir)
    apply, expected = DAMAGES[damage]
    apply(run_dir)
    before = checksums(run_dir)
    assert main(resume_argv(run_dir, 600)) == 2  # --steps 600 would rewrite config.yaml if it got that far
    line = one_error_line(capsys.readouterr().err)
    assert expected in line and "start afresh with another --run-dir" in line, line
    assert checksums(run_dir) == before


def test_a_replay_buffer_that_does_not_fit_fails_before_anything_is_written(base_run, tmp_path, capsys):
    """Whole files of the wrong shape pass the quick checks and fail on loading: still nothing written."""
    run_dir = tmp_path / "run"
    shutil.copytree(base_run, run_dir)
    state = run_dir / "last" / "replay_buffer" / "obs_state.npy"
    np.save(state, np.zeros((len(np.load(state)), 3), dtype=np.float32))
    before = checksums(run_dir)
    assert main(resume_argv(run_dir, 600)) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "obs_state.npy" in line and "does not fit" in line, line
    assert checksums(run_dir) == before


@pytest.mark.parametrize("steps", [200, "at", None])
def test_resume_with_nothing_left_to_train_is_refused_untouched(base_run, tmp_path, capsys, steps):
    run_dir = tmp_path / "run"
    shutil.copytree(base_run, run_dir)
    at = model_steps(run_dir / "last" / "model.zip")  # a rollout past 300: SAC collects 16 steps at a time
    steps = at if steps == "at" else steps
    before = checksums(run_dir)
    assert main(resume_argv(run_dir, steps)) == 2
    line = one_error_line(capsys.readouterr().err)
    given = f"--steps {steps}" if steps is not None else f"its train.total_steps ({BASE_STEPS})"
    assert f"is already at step {at}, so {given} leaves nothing to train" in line, line
    assert f"--steps N with N above {at}" in line, line
    assert checksums(run_dir) == before  # no config.yaml rewrite, no duplicated progress.csv row


def test_a_spent_time_budget_is_refused_untouched(base_run, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(base_run, run_dir)
    config = run_dir / "config.yaml"
    config.write_text(config.read_text().replace("budget_minutes: null", "budget_minutes: 0.001"))
    before = checksums(run_dir)
    assert main(resume_argv(run_dir, 600)) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "has spent its time budget" in line and "train.budget_minutes=0.001" in line, line
    assert "pass --minutes M with M above" in line, line
    assert checksums(run_dir) == before
    assert main([*resume_argv(run_dir, 600), "--minutes", "0.0015"]) == 2  # still spent: still untouched
    assert checksums(run_dir) == before


def test_a_folder_swap_cut_by_a_crash_is_undone_on_resume(base_run, tmp_path):
    """Killed between `last -> last.old` and `last.tmp -> last`: the previous checkpoint comes back."""
    run_dir = tmp_path / "run"
    shutil.copytree(base_run, run_dir)
    previous = checksums(run_dir / "last")
    (run_dir / "last").rename(run_dir / "last.old")
    shutil.copytree(run_dir / "last.old", run_dir / "last.tmp")
    _truncate(run_dir / "last.tmp" / "model.zip")
    assert load_policy_model(run_dir / "last.old" / "model.zip", "sac")  # eval still finds the checkpoint
    point = check_resume(run_dir, 600)
    assert (
        point.steps == model_steps(base_run / "last" / "model.zip")
        and checksums(run_dir / "last") == previous
    )
    assert not (run_dir / "last.old").exists()


def test_a_failed_start_removes_what_it_created_and_nothing_else(tmp_path, capsys):
    short = tmp_path / "short_road.xodr"
    short.write_text(straight_road_xodr(length_m=25.0))  # no route of 30 m: fails on the first reset
    nested = tmp_path / "new" / "deeper" / "run"
    assert main(train_argv(nested, 100, [*TINY_SAC, f"env.map={short}"])) == 2
    err = capsys.readouterr().err  # the run's first line, then the error once the first reset fails
    assert "found no route of at least 30 m" in one_error_line(err.strip().splitlines()[-1])
    assert not (tmp_path / "new").exists()

    def disk_full(model, checkpoint: Path) -> dict[str, float]:  # a fault at the first checkpoint
        raise OSError(28, "No space left on device")

    config = resolve_config("chen_sac", [*TINY_SAC, "train.validate_every=150"], steps=300)
    for run_dir in (nested, tmp_path / "mine"):
        if run_dir.name == "mine":
            run_dir.mkdir()  # an empty folder of the user's: it stays, empty
        with pytest.raises(OSError, match="No space left"):
            Trainer(config, run_dir, show_progress=False, validator=disk_full).run()
        assert not (tmp_path / "new").exists()
    assert (tmp_path / "mine").is_dir() and not any((tmp_path / "mine").iterdir())


def test_a_start_killed_before_its_first_checkpoint_is_named_as_such(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.yaml").write_text("name: chen_sac\n")
    (run_dir / "progress.csv").write_text("")
    assert main(train_argv(run_dir, 100)) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "killed before its first checkpoint" in line and "delete it" in line, line


def start_training(argv: list[str], log: Path, new_session: bool = False) -> subprocess.Popen:
    """`python -m vlmrl ARGV` with its output appended to `log`; `new_session`: in a process group of its
    own, as a batch scheduler starts it."""
    with open(log, "a") as handle:
        return subprocess.Popen(
            [sys.executable, "-m", "vlmrl", *argv],
            stdout=handle,
            stderr=subprocess.STDOUT,
            env=os.environ | {"PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"},
            start_new_session=new_session,
        )


def wait_for(condition, process: subprocess.Popen, log: Path, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert process.poll() is None, log.read_text()
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.05)


def test_sigterm_checkpoints_exits_143_and_the_run_resumes(tmp_path, capsys):
    run_dir, log = tmp_path / "run", tmp_path / "train.log"
    sets = [*TINY_SAC, "train.checkpoint_every=100000"]
    process = start_training(train_argv(run_dir, 100_000, sets), log)
    wait_for(lambda: (run_dir / "progress.csv").is_file() and len(logged_steps(run_dir)) >= 3, process, log)
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=60) == 143
    output = log.read_text()
    assert (
        "interrupted at step" in output
        and "SIGTERM: checkpoint saved" in output
        and "Traceback" not in output
    )
    steps = model_steps(run_dir / "last" / "model.zip")
    assert 150 <= steps < 100_000 and buffered_steps(run_dir) == steps

    assert main(resume_argv(run_dir, steps + 60)) == 0
    capsys.readouterr()
    resumed = model_steps(run_dir / "last" / "model.zip")
    assert resumed >= steps + 60 and buffered_steps(run_dir) == resumed
    logged = logged_steps(run_dir)
    assert logged == sorted(set(logged)) and logged[-1] == resumed


def test_sigterm_to_the_process_group_of_a_2_env_run_checkpoints_and_exits_143(tmp_path):
    """Slurm and Kubernetes signal the whole process group: the env workers outlive the signal, so the
    training process can still step them to its checkpoint."""
    run_dir, log = tmp_path / "run", tmp_path / "train.log"
    sets = [*TINY_SAC, "train.checkpoint_every=100000", "train.n_envs=2"]
    process = start_training(train_argv(run_dir, 100_000, sets), log, new_session=True)
    try:
        wait_for(
            lambda: (run_dir / "progress.csv").is_file() and len(logged_steps(run_dir)) >= 3, process, log
        )
        os.killpg(process.pid, signal.SIGTERM)
        assert process.wait(timeout=60) == 143, log.read_text()
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    output = log.read_text()
    assert "SIGTERM: checkpoint saved" in output and "Traceback" not in output, output
    steps = model_steps(run_dir / "last" / "model.zip")
    assert 150 <= steps < 100_000 and buffered_steps(run_dir) == steps


def test_stepping_an_env_whose_episode_ended_raises_until_reset():
    from vlmrl.worlds import make_env

    env = make_env("grid_small", "empty", seed=0)
    env.reset(seed=0)
    for _ in range(3000):
        _, _, terminated, truncated, info = env.step([1.0, 1.0])  # full lock: off the route soon
        if terminated or truncated:
            break
    assert terminated or truncated
    with pytest.raises(gym.error.ResetNeeded, match=rf"ended \({info['termination']}\): call reset"):
        env.step([0.0, 0.0])
    env.reset()
    env.step([0.0, 0.0])


def kill_and_resume(tmp_path: Path, kills: int, seed: int) -> None:
    """Train, SIGKILL at a random moment, resume, `kills` times; then finish in this process and check
    the run: every env step of its model in its replay buffer, progress.csv without a step twice, every
    checkpoint loadable, nothing half-written left behind."""
    print(f"kill moments drawn with seed {seed}")  # shown when the test fails, to replay it
    rng = random.Random(seed)
    run_dir, log = tmp_path / "run", tmp_path / "train.log"
    sets = [*TINY_SAC, "train.checkpoint_every=40", "train.log_every=20"]
    process = start_training(train_argv(run_dir, 1_000_000, sets), log)
    wait_for(lambda: (run_dir / "last" / "model.zip").is_file(), process, log)
    for kill in range(kills):
        if kill:  # a resumed attempt: from the moment it has checked the run and starts building
            process = start_training(resume_argv(run_dir), log)
            started = log.read_text().count(" -> ")
            wait_for(lambda started=started: log.read_text().count(" -> ") > started, process, log)
        time.sleep(rng.uniform(0.0, 2.0))
        process.kill()
        assert process.wait(timeout=30) == -signal.SIGKILL
    at_kill = check_resume(run_dir).steps
    assert main(resume_argv(run_dir, at_kill + 50)) == 0
    final = model_steps(run_dir / "last" / "model.zip")
    assert final >= at_kill + 50 and buffered_steps(run_dir) == final
    logged = logged_steps(run_dir)
    assert logged == sorted(set(logged)) and logged[-1] == final, logged
    assert load_policy_model(run_dir / "last" / "model.zip", "sac").num_timesteps == final
    for checkpoint in sorted((run_dir / "checkpoints").iterdir()):
        assert checkpoint.name.startswith("model_"), checkpoint  # no half-written .tmp left
        model_steps(checkpoint)
    assert sorted(p.name for p in run_dir.iterdir() if p.name.startswith("last")) == ["last"]


def test_sigkill_at_random_moments_loses_nothing_but_the_steps_since_the_checkpoint(tmp_path, capsys):
    kill_and_resume(tmp_path, kills=2, seed=0)


@pytest.mark.slow
def test_sigkill_many_times_in_a_row(tmp_path, capsys):
    kill_and_resume(tmp_path, kills=6, seed=int(time.time()))
