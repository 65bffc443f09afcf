"""`vlmrl experiment` end to end with the hidden `_smoke` suite (tiny Chen-SAC runs, one short test route):
--dry-run prints the grid and writes nothing; a 2-run suite that is interrupted mid-training resumes that
run from its checkpoint, finishes both with eval.json, then skips everything; a run without eval.json is
only evaluated; SIGTERM stops a suite as Ctrl-C does, with exit 143; a wall-clock budget is the trainer's
own, counted across resumes from the clock its checkpoint saves; bad input is one line, exit 2, nothing
written; the same grid runs as Ray tasks (slow)."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import shared_map_path

from vlmrl.cli import main
from vlmrl.experiment import SUITES, build_plan, make_budget, public_suites, run_suite
from vlmrl.rl.training import UNTIL_BUDGET_STEPS

SMOKE = ["_smoke", "--seeds", "2"]


def attempts(out: Path, run: str) -> list[str]:
    """The kinds and endings of a run's attempts, e.g. ['train:stopped', 'resume:finished', 'eval:finished']."""
    record = json.loads((out / "logs" / f"{run}.json").read_text())
    return [f"{a['kind']}:{a['ended']}" for a in record["attempts"]]


def saved_steps(run_dir: Path) -> int:
    from vlmrl.experiment.runfiles import saved_steps

    steps = saved_steps(run_dir / "last" / "model.zip")
    assert steps is not None
    return steps


def test_dry_run_prints_the_grid_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "main"
    assert main(["experiment", "main", "--dry-run", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert not out.exists()
    lines = printed.splitlines()
    assert lines[0].startswith("suite main: Tables 1-2")
    assert "1000000 steps per run; 3 seed(s); 45 runs" in printed
    header = next(line for line in lines if line.startswith("run "))
    for column in ("row", "config", "seed", "budget", "status", "overrides"):
        assert column in header
    for entry in SUITES["main"].entries:
        rows = [
            line for line in lines if line.split()[:1] and line.split()[0].startswith(entry.config + "-s")
        ]
        assert len(rows) == 3 and all("pending" in row for row in rows), entry.config
    assert "vlm_rl_ppo-s100" in printed and "chen_sac-s120" in printed

    assert main(["experiment", "ablation", "--dry-run", "--seeds", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "not run: VLM-RL-bev" in printed and "env.observation" in printed
    assert main(["experiment", "--list"]) == 0
    listed = capsys.readouterr().out
    assert all(name in listed for name in public_suites()) and "_smoke" not in listed
    assert not out.exists()


def test_towns_dry_run_trains_on_carlas_town02_and_tests_on_town01(tmp_path, capsys):
    for town in ("Town01", "Town02"):  # the suite's maps: skipped where they are absent
        shared_map_path(town)
    out = tmp_path / "towns"
    assert main(["experiment", "towns", "--dry-run", "--seeds", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "vlm_rl-town02-s100" in printed and "Town02.xodr" in printed and "Town01" in printed
    assert not out.exists()


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["nope"], "unknown suite 'nope'"),
        (["main", "--steps", "0"], "--steps must be at least 1"),
        (["main", "--budget-minutes", "0"], "--budget-minutes must be a positive"),
        (["main", "--steps", "5", "--budget-minutes", "1"], "give one budget"),
        (["main", "--out", "FILE"], "is a file"),
        (["main", "--out", "FILE/sub"], "is a file, not a folder"),
        (["main", "--out", "FULL"], "holds no suite.json"),
        (["main", "--seeds", "0"], "--seeds must be at least 1"),
        (["main", "--jobs", "0"], "--jobs must be at least 1"),
        (["main", "--set", "seed=3"], "use --seeds"),
        (["main", "--budget-minutes", "5", "--set", "train.budget_minutes=9"], "use --budget-minutes M"),
        (["main", "--set", "no_such.key=1"], "unknown key"),
        (["towns", "--set", "env.map=/no/such/Town02.xodr"], "/no/such/Town02.xodr not found"),
        (["clip-size"], "ViT-bigG-14/laion2b_s39b_b160k (vlm_rl_clip_bigg)"),
        (["clip-size", "--dry-run"], "ViT-B-32/laion2b_s34b_b79k (vlm_rl_clip_b32)"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, monkeypatch, argv, expected):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # no 3-second hub probe per model on an offline machine
    (tmp_path / "FILE").write_text("not a folder")
    (tmp_path / "FULL").mkdir()
    (tmp_path / "FULL" / "notes.txt").write_text("mine")
    out = tmp_path / "suite"
    argv = [str(tmp_path / a) if a.startswith(("FILE", "FULL")) else a for a in argv]
    if "--out" not in argv:
        argv += ["--out", str(out)]
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert main(["experiment", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vlmrl: error:") and expected in err and "\n" not in err, err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def test_interrupted_suite_resumes_its_run_then_skips_finished_runs(tmp_path, capsys):
    out = tmp_path / "smoke"
    argv = [*SMOKE, "--steps", "600", "--set", "train.checkpoint_every=100", "--out", str(out)]
    first, second = "chen_sac-s120", "chen_sac-s121"
    log = (tmp_path / "suite.log").open("w")
    process = subprocess.Popen(
        [sys.executable, "-m", "vlmrl", "experiment", *argv],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=os.environ | {"PYTHONUNBUFFERED": "1"},
    )
    deadline = time.monotonic() + 120
    while not (out / first / "last" / "model.zip").is_file():
        assert process.poll() is None and time.monotonic() < deadline, (tmp_path / "suite.log").read_text()
        time.sleep(0.1)
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=60) == 130, (tmp_path / "suite.log").read_text()
    manifest = json.loads((out / "suite.json").read_text())
    assert manifest["state"] == "interrupted"
    assert manifest["status"][first]["state"] == "interrupted"
    assert manifest["status"][second]["state"] == "pending" and not (out / second).exists()
    assert attempts(out, first) == ["train:stopped"] and not (out / "logs" / f"{first}.pid").exists()
    stopped_at = saved_steps(out / first)
    assert 100 <= stopped_at < 600

    other = [a for a in argv if a not in ("--steps", "600")]
    assert main(["experiment", *other]) == 2  # other settings than the manifest's
    assert "was written for budget --steps 600, not --steps 1000000" in capsys.readouterr().err

    started = time.perf_counter()
    assert main(["experiment", *argv]) == 0
    resumed_s = time.perf_counter() - started
    assert attempts(out, first) == ["train:stopped", "resume:finished", "eval:finished"]
    assert attempts(out, second) == ["train:finished", "eval:finished"]
    with open(out / first / "progress.csv") as handle:
        steps = [float(row["time/total_timesteps"]) for row in csv.DictReader(handle)]
    assert steps[0] <= 100 and steps[-1] >= 600  # one log continued from the checkpoint, not restarted
    assert saved_steps(out / first) >= 600
    for run in (first, second):
        document = json.loads((out / run / "eval" / "eval.json").read_text())
        assert document["policy"]["checkpoint"]["which"] == "last" and document["summary"][0]["episodes"] == 1
    manifest = json.loads((out / "suite.json").read_text())
    assert (
        manifest["state"] == "done"
        and manifest["flags"] == "_smoke --steps 600 --seeds 2 --set train.checkpoint_every=100"
    )
    assert {s["state"] for s in manifest["status"].values()} == {"done"}
    assert manifest["status"][first]["eval"]["episodes"] == 1
    capsys.readouterr()

    started = time.perf_counter()
    assert main(["experiment", *argv]) == 0  # everything done: nothing is run again
    assert time.perf_counter() - started < min(10.0, resumed_s / 3)
    assert "2 done, 0 to evaluate, 0 to train" in capsys.readouterr().err
    assert attempts(out, second) == ["train:finished", "eval:finished"]

    for path in sorted((out / second / "eval").iterdir()):
        path.unlink()
    (out / second / "eval").rmdir()
    assert main(["experiment", *argv, "--dry-run"]) == 0
    assert "trained (" in capsys.readouterr().out
    assert main(["experiment", *argv]) == 0  # trained, no eval.json: evaluated only
    assert attempts(out, second) == ["train:finished", "eval:finished", "eval:finished"]
    assert (out / second / "eval" / "eval.json").is_file()


def test_a_suite_stopped_by_sigterm_checkpoints_its_run_and_exits_143(tmp_path):
    """SIGTERM (a scheduler's preemption) stops the suite as Ctrl-C does, with the shell's code for it."""
    out, log = tmp_path / "smoke", tmp_path / "suite.log"
    run = "chen_sac-s120"
    with log.open("w") as handle:
        process = subprocess.Popen(
            [sys.executable, "-m", "vlmrl", "experiment", "_smoke", "--seeds", "1", "--out", str(out)],
            stdout=handle,
            stderr=subprocess.STDOUT,
            env=os.environ | {"PYTHONUNBUFFERED": "1"},
        )
    train_log = out / "logs" / f"{run}.train.log"
    deadline = time.monotonic() + 120
    while not (train_log.is_file() and "vlmrl train: chen_sac" in train_log.read_text()):
        assert process.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.1)
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=60) == 143, log.read_text()
    assert json.loads((out / "suite.json").read_text())["state"] == "interrupted"
    assert attempts(out, run) == ["train:stopped"] and (out / run / "last" / "model.zip").is_file()


def test_wall_clock_budget_is_the_trainers_and_counts_across_resumes(tmp_path, capsys):
    out = tmp_path / "minutes"
    budget_s = 12.0
    argv = ["experiment", "_smoke", "--seeds", "1", "--budget-minutes", str(budget_s / 60), "--out", str(out)]
    assert main(argv) == 0
    run = "chen_sac-s120"
    assert attempts(out, run) == ["train:budget", "eval:finished"]
    record = json.loads((out / "logs" / f"{run}.json").read_text())
    train_argv = record["attempts"][0]["argv"]
    assert train_argv[train_argv.index("--minutes") + 1] == "0.2"
    saved = yaml.safe_load((out / run / "config.yaml").read_text())["train"]
    assert saved["budget_minutes"] == 0.2
    assert saved["total_steps"] == UNTIL_BUDGET_STEPS  # the budget ends it: the learning rate does not decay
    assert "vlmrl train: stopped at its time budget" in (out / "logs" / f"{run}.train.log").read_text()
    trainer = out / run / "last" / "trainer.json"
    clock = json.loads(trainer.read_text())["clock"]
    assert budget_s / 60 <= clock["minutes"] < (budget_s + 5) / 60
    steps = saved_steps(out / run)
    assert 0 < steps < 1_000_000
    assert (out / run / "eval" / "eval.json").is_file()
    assert json.loads((out / "suite.json").read_text())["budget"] == {
        "kind": "minutes",
        "value": budget_s / 60,
    }

    # Time left (as after a stop): the resumed attempt trains just that, from the clock in trainer.json;
    # the run's config.yaml is not rewritten.
    document = json.loads(trainer.read_text())
    document["clock"]["minutes"] = (budget_s - 3.0) / 60
    trainer.write_text(json.dumps(document))
    config_before = (out / run / "config.yaml").read_bytes()
    shutil.rmtree(out / run / "eval")
    assert main(argv) == 0
    assert attempts(out, run) == ["train:budget", "eval:finished", "resume:budget", "eval:finished"]
    resumed = json.loads((out / "logs" / f"{run}.json").read_text())["attempts"][2]
    assert "--resume" in resumed["argv"] and "--set" not in resumed["argv"]
    assert (out / run / "config.yaml").read_bytes() == config_before
    clock = json.loads(trainer.read_text())["clock"]
    assert budget_s / 60 <= clock["minutes"] < (budget_s + 5) / 60
    assert saved_steps(out / run) > steps
    capsys.readouterr()

    # A process left working on a run (its suite was killed) keeps a restart from touching that run.
    code = "import time; time.sleep(60)"
    orphan = subprocess.Popen([sys.executable, "-c", code, str(out / run)])
    try:
        pid = {"pid": orphan.pid, "host": socket.gethostname(), "kind": "train"}
        (out / "logs" / f"{run}.pid").write_text(json.dumps(pid))
        assert main(argv) == 2
        assert f"still being worked on by pid {orphan.pid}" in capsys.readouterr().err
    finally:
        orphan.kill()
        orphan.wait()
    assert main([*argv, "--dry-run"]) == 0  # gone: the stale pid file is ignored


@pytest.mark.slow
def test_the_grid_runs_as_ray_tasks_into_the_same_layout(tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        out = tmp_path / "ray"
        plan = build_plan("_smoke", make_budget(300, None), 2, [], out)
        assert run_suite(plan, ray_address="auto") == 0
    finally:
        ray.shutdown()
    for run in ("chen_sac-s120", "chen_sac-s121"):
        assert saved_steps(out / run) >= 300
        assert (out / run / "eval" / "eval.json").is_file()
        assert attempts(out, run) == ["train:finished", "eval:finished"]
    assert json.loads((out / "suite.json").read_text())["state"] == "done"
