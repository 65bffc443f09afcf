"""`vlmrl train` end to end on the small shipped town with a tiny random-init encoder: SAC and PPO runs
finish and write checkpoints and logs, --resume continues the step count and the replay buffer, Ctrl-C
checkpoints, the CPU profile is recorded, and bad input is one line with exit code 2 and no files."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from stable_baselines3.common.save_util import load_from_zip_file

from vlmrl.cli import main
from vlmrl.core.machine import usable_cpus
from vlmrl.rl import profiles
from vlmrl.rl.profiles import CPU_CHANGES, MULTI_CORE_SAC_CHANGES, NATIVE_BF16_CHANGES
from vlmrl.rl.training import resolve_config
from vlmrl.vlm import torch_encoder
from vlmrl.vlm.open_clip_backend import TINY_TEST_ARCH, OpenClipEncoder

SMALL_SAC = [
    "algo.sac.learning_starts=100",
    "algo.sac.train_freq=16",
    "algo.sac.gradient_steps=2",
    "algo.sac.batch_size=16",
    "algo.sac.buffer_size=3000",
    "train.checkpoint_every=150",
    "train.log_every=50",
    "train.labeller_queue=64",
]
SMALL_PPO = [
    "algo.ppo.n_steps=64",
    "algo.ppo.batch_size=32",
    "algo.ppo.n_epochs=2",
    "train.checkpoint_every=150",
    "train.log_every=50",
    "train.labeller_queue=64",
]


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    encoder = OpenClipEncoder.random_init(TINY_TEST_ARCH, seed=0, device="cpu", precision="fp32")
    return encoder.save_folder(tmp_path_factory.mktemp("encoder") / "tiny")


def train(config: str, run_dir: Path, steps: int, sets: list[str], *extra: str) -> int:
    argv = ["train", "--config", config, "--steps", str(steps), "--run-dir", str(run_dir), "--no-progress"]
    for item in sets:
        argv += ["--set", item]
    return main(argv + list(extra))


def saved_timesteps(path: Path) -> int:
    data, _, _ = load_from_zip_file(path)
    return int(data["num_timesteps"])


def log_rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "progress.csv") as handle:
        return list(csv.DictReader(handle))


@pytest.mark.parametrize("in_worker", [False, True], ids=["inline", "collect_in_worker"])
def test_sac_run_writes_checkpoints_and_logs_and_resume_continues(tmp_path, tiny_model, capsys, in_worker):
    run_dir = tmp_path / "sac"
    sets = [f"vlm.model={tiny_model}", *SMALL_SAC, f"train.collect_in_worker={in_worker}"]
    # 400 steps end on a periodic log row (log_every 50, train_freq 16): the end of training adds none.
    assert train("vlm_rl", run_dir, 400, sets) == 0
    last_line = capsys.readouterr().err.strip().splitlines()[-1]
    assert last_line.startswith("vlmrl train: finished at step 400") and "episode" in last_line
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert saved["vlm"]["model"] == str(tiny_model) and saved["train"]["total_steps"] == 400
    assert saved["profile"]["name"] in ("cpu", "gpu")
    assert (run_dir / "checkpoints" / "model_150_steps.zip").is_file()
    assert (run_dir / "checkpoints" / "model_300_steps.zip").is_file()
    assert any(p.name.startswith("events.out.tfevents") for p in run_dir.iterdir())
    first_steps = saved_timesteps(run_dir / "last" / "model.zip")
    assert first_steps == 400
    buffer = json.loads((run_dir / "last" / "replay_buffer" / "buffer.json").read_text())
    assert buffer["rows_added"] == first_steps
    rows = log_rows(run_dir)
    for key in (
        "metrics/AS",
        "metrics/RC",
        "metrics/CR",
        "metrics/TCF",
        "labeller/lag_steps",
        "semantic/score_mean",
        "ended_by/off_route",
        "collided_by/rear_end",
        "collided_by/partner_standing",
    ):
        assert key in rows[-1]
    assert "train/critic_loss" in rows[-1] and rows[-1]["train/critic_loss"] != ""
    assert [int(float(row["time/total_timesteps"])) for row in rows] == [50 * k for k in range(1, 9)]
    first_rows = len(rows)

    assert main(["train", "--run-dir", str(run_dir), "--resume", "--steps", "550", "--no-progress"]) == 0
    resumed_steps = saved_timesteps(run_dir / "last" / "model.zip")
    assert resumed_steps >= 550
    buffer = json.loads((run_dir / "last" / "replay_buffer" / "buffer.json").read_text())
    assert buffer["rows_added"] == resumed_steps  # the saved buffer was continued, not refilled from 0
    rows = log_rows(run_dir)
    assert len(rows) > first_rows
    assert float(rows[-1]["time/total_timesteps"]) >= 450 and float(rows[0]["time/total_timesteps"]) <= 100


def test_ppo_run_writes_checkpoints_and_logs(tmp_path, tiny_model):
    run_dir = tmp_path / "ppo"
    assert train("vlm_rl_ppo", run_dir, 300, [f"vlm.model={tiny_model}", *SMALL_PPO]) == 0
    assert (run_dir / "checkpoints" / "model_150_steps.zip").is_file()
    assert saved_timesteps(run_dir / "last" / "model.zip") >= 300
    rows = log_rows(run_dir)
    assert rows[-1]["train/value_loss"] != "" and rows[-1]["semantic/score_mean"] != ""


def test_cpu_profile_changes_are_applied_and_recorded():
    cpu = resolve_config("vlm_rl", profile="cpu")
    bf16 = NATIVE_BF16_CHANGES if torch_encoder.cpu_supports_bf16() else {}
    worker = MULTI_CORE_SAC_CHANGES if usable_cpus() >= 2 else {}
    assert cpu.profile.name == "cpu" and cpu.profile.changes == {**bf16, **CPU_CHANGES["sac"], **worker}
    assert cpu.algo.sac.gradient_steps == CPU_CHANGES["sac"]["algo.sac.gradient_steps"]
    assert cpu.algo.sac.shared_encoder and not resolve_config("vlm_rl", profile="gpu").algo.sac.shared_encoder
    gpu = resolve_config("vlm_rl", profile="gpu")
    assert gpu.profile.changes == {} and gpu.algo.sac.gradient_steps == 64 and gpu.algo.sac.batch_size == 256
    mine = resolve_config("vlm_rl", ["algo.sac.batch_size=32"], profile="cpu")
    assert mine.algo.sac.batch_size == 32 and "algo.sac.batch_size" not in mine.profile.changes
    assert resolve_config("vlm_rl_ppo", profile="cpu").profile.changes == {**bf16, **CPU_CHANGES["ppo"]}


@pytest.mark.parametrize("cpus", [1, 2])
def test_cpu_profile_collects_in_a_worker_where_sac_has_a_second_core(monkeypatch, cpus):
    """SB3's loop leaves a second core idle, and a collection worker used it for 29 % more env steps per
    minute; never for PPO, on one core (a pinned `bench learn --vs` run) or against a CARLA server."""
    monkeypatch.setattr(profiles, "usable_cpus", lambda: cpus)
    sac = resolve_config("vlm_rl", profile="cpu")
    assert sac.train.collect_in_worker is (cpus >= 2)
    assert ("train.collect_in_worker" in sac.profile.changes) is (cpus >= 2)
    assert not resolve_config("vlm_rl", profile="gpu").train.collect_in_worker
    assert not resolve_config("vlm_rl_ppo", profile="cpu").train.collect_in_worker
    assert not resolve_config("vlm_rl", ["env.world=carla"], profile="cpu").train.collect_in_worker
    mine = resolve_config("vlm_rl", ["train.collect_in_worker=false"], profile="cpu")
    assert not mine.train.collect_in_worker and "train.collect_in_worker" not in mine.profile.changes


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this OS")
def test_usable_cpus_follow_the_affinity_mask():
    from conftest import only_cpus

    everything = os.sched_getaffinity(0)
    with only_cpus({min(everything)}):
        assert usable_cpus() == 1
    assert usable_cpus() == len(everything)


@pytest.mark.parametrize("native", [True, False])
def test_cpu_profile_uses_bf16_only_where_the_cpu_has_it(monkeypatch, native):
    """Emulated bf16 made a SAC gradient step 14x slower on an AVX2-only CPU: the profile leaves it off there."""
    monkeypatch.setattr(torch_encoder, "cpu_supports_bf16", lambda: native)
    for config in ("vlm_rl", "vlm_rl_ppo"):
        resolved = resolve_config(config, profile="cpu")
        assert resolved.algo.autocast_bf16 is native
        assert ("algo.autocast_bf16" in resolved.profile.changes) is native
    assert resolve_config("vlm_rl", ["algo.autocast_bf16=true"], profile="cpu").algo.autocast_bf16


def test_bf16_chosen_on_another_cpu_resumes_and_evaluates_in_fp32_here(monkeypatch, tmp_path, capsys):
    """A run the cpu profile started in bf16 (on a CPU that has it) resumes in fp32 on one that would
    emulate bf16, saying so; its checkpoints load for evaluation in fp32 there too."""
    from vlmrl.rl.checkpoints import load_policy_model
    from vlmrl.rl.extractor import BevStateExtractor

    def extractors_bf16(model) -> set[bool]:
        return {m.autocast_bf16 for m in model.policy.modules() if isinstance(m, BevStateExtractor)}

    run_dir = tmp_path / "bf16"
    monkeypatch.setattr(torch_encoder, "cpu_supports_bf16", lambda: True)
    assert train("chen_sac", run_dir, 160, SMALL_SAC, "--profile", "cpu") == 0
    assert extractors_bf16(load_policy_model(run_dir / "last" / "model.zip", "sac")) == {True}
    capsys.readouterr()

    monkeypatch.setattr(torch_encoder, "cpu_supports_bf16", lambda: False)
    assert extractors_bf16(load_policy_model(run_dir / "last" / "model.zip", "sac")) == {False}
    assert main(["train", "--run-dir", str(run_dir), "--resume", "--steps", "200", "--no-progress"]) == 0
    assert "no native bf16" in capsys.readouterr().err
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert saved["algo"]["autocast_bf16"] is False and "algo.autocast_bf16" not in saved["profile"]["changes"]
    data, _, _ = load_from_zip_file(run_dir / "last" / "model.zip")
    assert data["policy_kwargs"]["features_extractor_kwargs"]["autocast_bf16"] is False
    assert saved_timesteps(run_dir / "last" / "model.zip") >= 200


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--config", "no_such_method", "--run-dir", "RUN"], "unknown config 'no_such_method'"),
        (["--set", "reward.method=nope", "--run-dir", "RUN"], "unknown reward method 'nope'"),
        (
            ["--config", "chen_sac", "--set", "env.world=carla", "--set", "carla.port=9", "--run-dir", "RUN"],
            "no CARLA server answers at 127.0.0.1:9",
        ),
        (["--config", "vlm_rl_clip_bigg", "--run-dir", "RUN"], "ViT-bigG-14"),
        (["--config", "chen_sac", "--set", "env.map=no_such_town", "--run-dir", "RUN"], "no_such_town"),
        (["--config", "chen_sac", "--steps", "0", "--run-dir", "RUN"], "--steps must be at least 1"),
        (
            ["--config", "vlm_rl_ppo", "--set", "train.collect_in_worker=true", "--run-dir", "RUN"],
            "train.collect_in_worker needs algo.name: sac",
        ),
        (["--resume"], "--resume needs --run-dir"),
        (["--resume", "--run-dir", "RUN", "--seed", "3"], "drop --seed"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, argv, expected):
    run_dir = tmp_path / "run"
    started = time.perf_counter()
    assert main(["train", *(str(run_dir) if a == "RUN" else a for a in argv)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vlmrl: error:") and expected in err and "\n" not in err
    assert not run_dir.exists()
    assert time.perf_counter() - started < 30


def test_non_empty_run_dir_without_resume_is_refused_untouched(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "notes.txt").write_text("mine")
    assert main(["train", "--config", "chen_sac", "--run-dir", str(run_dir)]) == 2
    err = capsys.readouterr().err.strip()
    assert "not empty" in err and "--resume" in err and "\n" not in err
    assert [p.name for p in run_dir.iterdir()] == ["notes.txt"] and (
        run_dir / "notes.txt"
    ).read_text() == "mine"
    assert main(["train", "--run-dir", str(run_dir), "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err


def test_list_prints_every_method_config(capsys):
    assert main(["train", "--list"]) == 0
    out = capsys.readouterr().out
    for name in ("vlm_rl", "vlm_rl_ppo", "chen_sac", "tirl_ppo", "lord_speed", "vlm_rl_clip_bigg"):
        assert f"\n{name} " in out


@pytest.mark.parametrize("in_worker", [False, True], ids=["inline", "collect_in_worker"])
def test_ctrl_c_saves_a_checkpoint_and_exits_cleanly(tmp_path, in_worker):
    run_dir = tmp_path / "interrupted"
    command = [sys.executable, "-m", "vlmrl", "train", "--config", "chen_sac", "--run-dir", str(run_dir)]
    command += ["--steps", "100000", "--no-progress"]
    for item in [*SMALL_SAC, "train.checkpoint_every=100000", f"train.collect_in_worker={in_worker}"]:
        command += ["--set", item]
    process = subprocess.Popen(
        command, stderr=subprocess.PIPE, text=True, env=os.environ | {"PYTHONUNBUFFERED": "1"}
    )
    deadline = time.monotonic() + 120
    while not (run_dir / "progress.csv").is_file() or len(log_rows(run_dir)) < 2:
        assert process.poll() is None and time.monotonic() < deadline
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err  # as a shell reports a process stopped by SIGINT
    assert "interrupted at step" in err and "--resume" in err
    steps = saved_timesteps(run_dir / "last" / "model.zip")
    assert 100 <= steps < 100000
    buffer = json.loads((run_dir / "last" / "replay_buffer" / "buffer.json").read_text())
    assert buffer["rows_added"] == steps  # the step the stop cut short is stored too


# The default learners' code paths with fewer gradient steps (a smoke test, not a learning test); 1000
# steps hold one PPO rollout of the default 1024 and over 50 SAC update phases.
SMOKE_SETS = {
    "vlm_rl": [*SMALL_SAC[:1], "algo.sac.gradient_steps=2", "algo.sac.batch_size=32"],
    "vlm_rl_ppo": ["algo.ppo.n_epochs=2"],
}


@pytest.mark.parametrize(("config", "sets"), SMOKE_SETS.items())
def test_smoke_1000_steps(tmp_path, tiny_model, config, sets):
    run_dir = tmp_path / config
    assert train(config, run_dir, 1000, [f"vlm.model={tiny_model}", "train.checkpoint_every=500", *sets]) == 0
    assert (run_dir / "checkpoints" / "model_500_steps.zip").is_file()
    assert saved_timesteps(run_dir / "last" / "model.zip") >= 1000
    last_row = log_rows(run_dir)[-1]
    assert float(last_row["time/total_timesteps"]) >= 1000 and last_row["labeller/frames_per_second"] != ""


def test_validation_keeps_the_best_checkpoint_chosen_on_validation_routes(tmp_path):
    from vlmrl.rl.training import validation_key

    run_dir = tmp_path / "validated"
    sets = [*SMALL_SAC, "algo.net_arch=[32,32]", "train.validate_every=150", "train.validation_routes=2"]
    assert train("chen_sac", run_dir, 300, [*sets, "train.validation_seeds=[0,4]"]) == 0
    with open(run_dir / "validation.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["step"]) for r in rows] == [150, 300] and [r["episodes"] for r in rows] == ["4", "4"]
    best = json.loads((run_dir / "best" / "validation.json").read_text())
    ranked = max(rows, key=lambda r: (float(r["SR"]), float(r["RC"]), -float(r["CR"])))
    first_best = next(
        r
        for r in rows
        if validation_key({k: float(ranked[k]) for k in ("SR", "RC", "CR")})
        == validation_key({k: float(r[k]) for k in ("SR", "RC", "CR")})
    )
    assert best["step"] == int(first_best["step"]) and best["summary"]["episodes"] == 4  # 2 routes x 2 seeds
    assert saved_timesteps(run_dir / "best" / "model.zip") == best["step"]
    out = tmp_path / "eval"
    argv = ["eval", str(run_dir), "--checkpoint", "best", "--traffic", "regular", "--only-routes", "0"]
    assert main([*argv, "--out", str(out), "--no-progress"]) == 0
    assert json.loads((out / "eval.json").read_text())["summary"]


def test_a_time_budget_ends_the_run_and_is_what_the_progress_bar_counts(tmp_path, capsys):
    # n-step returns and crash windows through the shared-encoder learner on the way: the real trainer,
    # buffer and update
    sets = [*SMALL_SAC, "algo.sac.learning_starts=20", "algo.sac.n_steps=3", "algo.sac.shared_encoder=true"]
    sets += ["algo.sac.crash_share=0.25", "algo.sac.crash_window_steps=15"]
    argv = ["train", "--config", "chen_sac", "--steps", "1000000", "--minutes", "0.1"]
    argv += ["--run-dir", str(tmp_path / "run")]
    assert main([*argv, *(arg for item in sets for arg in ("--set", item))]) == 0
    err = capsys.readouterr().err
    assert "/0.1 min" in err and " steps " in err
    trainer = json.loads((tmp_path / "run" / "last" / "trainer.json").read_text())
    assert 0.1 <= trainer["clock"]["minutes"] < 0.5
    assert saved_timesteps(tmp_path / "run" / "last" / "model.zip") > 40  # updates began at step 36
    kwargs = load_from_zip_file(tmp_path / "run" / "last" / "model.zip")[0]["replay_buffer_kwargs"]
    assert (kwargs["crash_share"], kwargs["crash_window_steps"]) == (0.25, 15)  # and so has a resumed run
    assert yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())["train"]["budget_minutes"] == 0.1


def test_timed_validation_alone_validates_also_after_resume(tmp_path):
    """`bench learn`'s cadence (train.validate_every=0, validate_every_minutes set) validates in a fresh
    run and in one continued with --resume --minutes M after its budget is spent, as the refusal advises,
    each time also the checkpoint the budget ends the run with; the run's config.yaml keeps the new budget."""
    run_dir = tmp_path / "timed"
    sets = [*SMALL_SAC, "algo.net_arch=[32,32]", "train.validate_every=0", "train.validation_routes=1"]
    sets += ["train.validation_seeds=[0]", "train.validate_every_minutes=0.07", "train.budget_minutes=0.1"]
    argv = ["train", "--config", "chen_sac", "--steps", "1000000", "--run-dir", str(run_dir), "--no-progress"]
    assert main([*argv, *(arg for item in sets for arg in ("--set", item))]) == 0

    def validated_steps() -> list[int]:
        with open(run_dir / "validation.csv") as handle:
            return [int(row["step"]) for row in csv.DictReader(handle)]

    first = validated_steps()
    assert len(first) == 2 and (run_dir / "best" / "validation.json").is_file()  # at 0.07 and at the end
    assert first[-1] + 1 == saved_timesteps(run_dir / "last" / "model.zip")
    log = run_dir / "validation.csv"
    older = [row[:4] + row[5:] for row in csv.reader(log.read_text().splitlines())]
    assert older[0][3] == "gradient_steps" and "episodes" not in older[0]
    log.write_text("".join(",".join(row) + "\n" for row in older))  # as a run of before the column wrote it
    resume = ["train", "--run-dir", str(run_dir), "--resume", "--no-progress"]
    assert main(resume) == 2  # the budget is spent
    assert main([*resume, "--minutes", "0.2"]) == 0
    resumed = validated_steps()
    assert resumed[: len(first)] == first and len(resumed) > len(first) and resumed[-1] > first[-1]
    with open(log) as handle:
        episodes = [row["episodes"] for row in csv.DictReader(handle)]
    assert episodes == [""] * len(first) + ["1"] * (len(resumed) - len(first))
    assert resumed[-1] + 1 == saved_timesteps(run_dir / "last" / "model.zip")
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["train"]["budget_minutes"] == 0.2


def test_validation_counts_cpu_minutes_only_under_a_cpu_budget_alone():
    from vlmrl.config import TrainConfig
    from vlmrl.rl.training import TrainingClock, time_budgets, validation_clock

    clock = TrainingClock(minutes=7.0, cpu_minutes=3.0)
    for budgets, expected in (
        ({"budget_cpu_minutes": 10}, 3.0),
        ({"budget_minutes": 10}, 7.0),
        ({"budget_minutes": 10, "budget_cpu_minutes": 10}, 7.0),
        ({}, 7.0),
    ):
        train = TrainConfig.model_validate(budgets)
        assert validation_clock(time_budgets(train, clock), clock)() == pytest.approx(expected, abs=0.01)
