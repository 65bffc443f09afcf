"""`vlmrl bench learn`: a time-budgeted run end to end, and its bad inputs (one line, exit 2, nothing written)."""

from __future__ import annotations

import json
import os

import pytest

from vlmrl.cli import main

TINY = [
    "algo.sac.learning_starts=100",
    "algo.sac.train_freq=16",
    "algo.sac.gradient_steps=2",
    "algo.sac.batch_size=16",
    "algo.sac.buffer_size=3000",
    "algo.net_arch=[32,32]",
    "train.validation_routes=1",
    "train.validation_seeds=[0]",
]


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--minutes", "1", "--eval-every-minutes", "2"], "budget is too short to evaluate"),
        (["--minutes", "0"], "positive, finite number of minutes"),
        (["--cpu-minutes", "inf"], "positive, finite number of minutes"),
        (["--minutes", "1", "--config", "no_such_config"], "no_such_config"),
        (["--minutes", "1", "--vs", "no_such_config"], "no_such_config"),
        (["--minutes", "1", "--map", "no_such_town"], "no_such_town"),
        (["--minutes", "1", "--test-seeds", "-1"], "--test-seeds"),
        (["--minutes", "1", "--set", "train.validation_routes=50"], "out of range"),
        (["--minutes", "1", "--test-scenarios", "nope"], "unknown scenario 'nope'"),
        (["--minutes", "1", "--test-scenarios", "cut_in", "--set", "env.world=carla"], "simulator only"),
        (["--minutes", "1", "--test-scenario-traffic", "regular"], "name the presets too"),
        (["--minutes", "1", "--test-scenarios", "cut_in", "--test-scenario-traffic", "heavy"], "'heavy'"),
        (
            ["--minutes", "1", "--test-scenarios", "cut_in", "--test-scenario-traffic", "regular,heavy"],
            "'heavy'",
        ),
        (
            ["--minutes", "1", "--test-scenarios", "cut_in", "--test-scenario-traffic", ","],
            "names no density",
        ),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, argv, expected):
    run_dir = tmp_path / "runs"
    assert main(["bench", "learn", *argv, "--run-dir", str(run_dir), "--json"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vlmrl: error:") and expected in err and "\n" not in err
    assert not run_dir.exists()


def test_a_map_that_cannot_host_a_test_scenario_is_refused_before_training(tmp_path, capsys):
    from conftest import straight_road_xodr

    road = tmp_path / "straight.xodr"
    road.write_text(straight_road_xodr(length_m=300.0))
    argv = ["bench", "learn", "--minutes", "1", "--map", str(road), "--test-scenarios", "cut_in"]
    assert main([*argv, "--run-dir", str(tmp_path / "runs"), "--json"]) == 2
    assert "cannot host scenario 'cut_in'" in capsys.readouterr().err and not (tmp_path / "runs").exists()


def test_an_earlier_result_in_the_folder_is_refused_untouched(tmp_path, capsys):
    (tmp_path / "bench_learn.json").write_text("{}")
    assert main(["bench", "learn", "--minutes", "1", "--run-dir", str(tmp_path), "--json"]) == 2
    assert "bench_learn.json exists" in capsys.readouterr().err
    assert (tmp_path / "bench_learn.json").read_text() == "{}" and len(list(tmp_path.iterdir())) == 1


def test_reference_minutes_scale_a_cpu_budget_by_the_cpu_rate_and_a_wall_budget_by_the_wall_rate():
    from vlmrl.bench.learn import REFERENCE_UPDATES_PER_S, reference_minutes

    # A machine as fast as the reference per CPU-second, shared with another process: half the wall rate.
    shared = {
        "sac_updates_per_second": REFERENCE_UPDATES_PER_S / 2,
        "sac_updates_per_cpu_second": REFERENCE_UPDATES_PER_S,
    }
    assert reference_minutes(60.0, "cpu", shared) == 60.0
    assert reference_minutes(60.0, "wall", shared) == 30.0


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this OS")
def test_vs_runs_are_pinned_to_cores_of_the_affinity_mask():
    from conftest import only_cpus

    from vlmrl.bench.learn import _vs_core

    everything = os.sched_getaffinity(0)
    with only_cpus({max(everything)}):  # a `taskset` without the machine's first cores
        assert _vs_core(0) == _vs_core(1) == max(everything)
    cores = sorted(everything)
    assert [_vs_core(0), _vs_core(1)] == [cores[0], cores[1 % len(cores)]]


@pytest.mark.slow
def test_a_one_minute_budget_trains_validates_and_tests(tmp_path, capsys):
    sets = [arg for item in TINY for arg in ("--set", item)]
    argv = ["bench", "learn", "--config", "chen_sac", "--minutes", "0.5", "--eval-every-minutes", "0.2"]
    argv += [
        "--test-seeds",
        "0",
        "--test-scenarios",
        "queue_ahead",
        "--test-scenario-traffic",
        "empty",
        "regular",
    ]
    assert main([*argv, "--run-dir", str(tmp_path), "--no-progress", "--json", *sets]) == 0
    result = json.loads(capsys.readouterr().out)
    (run,) = result["runs"]
    assert [round(p["minutes"], 1) for p in run["curve"]] == [0.2, 0.4, 0.5]  # and where the budget ended it
    assert run["test"]["episodes"] == 10 and run["tested_checkpoint"] == "best"
    assert set(run["minutes_to_validation_sr"]) == {"0.5", "0.8", "0.9"}
    speed = result["machine_speed"]
    assert speed["sac_updates_per_second"] > 0 and speed["sac_updates_per_cpu_second"] > 0
    assert json.loads((tmp_path / "bench_learn.json").read_text()) == result  # kept beside the runs
    # The test episodes are also the run's eval/eval.json, where `vlmrl report` looks for them.
    document = json.loads((tmp_path / "0-chen_sac" / "eval" / "eval.json").read_text())
    assert document["overall"]["SR"] == pytest.approx(run["test"]["SR"])
    assert document["overall"]["episodes"] == 10
    crashed = {m: n for m, n in document["overall"]["collisions_by_manner"].items() if n["collisions"]}
    assert run["test"]["collisions_by_manner"] == crashed  # the manners of its vehicle collisions, if any
    # The scenario test: 30 queue_ahead episodes of the same checkpoint per density asked for, their
    # eval.json beside the routes'.
    rows = run["test_scenarios"]
    assert [(r["scenario"], r["traffic"], r["episodes"]) for r in rows] == [
        ("queue_ahead", "empty", 30),
        ("queue_ahead", "regular", 30),
    ]
    scenarios = json.loads((tmp_path / "0-chen_sac" / "eval_scenarios" / "eval.json").read_text())
    assert [r["SR"] for r in scenarios["scenarios"]["summary"]] == pytest.approx([r["SR"] for r in rows])
    assert scenarios["policy"]["checkpoint"]["which"] == "best"
    assert document["policy"]["checkpoint"]["which"] == "best"
