"""A checkpoint round trip: train a tiny Chen-SAC run for 300 steps, evaluate it on two routes through
`vlmrl eval`, by run folder, step and file; the same checkpoint gives the same eval.json in one process
or two, eval.json records the checkpoint's sha256 and the run's config, and is never overwritten
without --force."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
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


def test_failed_episodes_of_a_checkpoint_are_recorded_on_video(run_dir, tmp_path, capsys):
    """`--video-failures DIR`: an MP4 per failed episode, each from a replay that repeated the evaluated
    episode, listed in --json; a second eval into the same folder is refused and leaves them as they were."""
    videos = tmp_path / "videos"
    argv = ["eval", str(run_dir), *TWO_ROUTES, "--video-failures", str(videos), "--json"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    printed = json.loads(capsys.readouterr().out)
    failed = [
        r for r in json.loads((tmp_path / "a" / "eval.json").read_text())["records"] if not r["success"]
    ]
    assert failed  # 300 training steps and 120 evaluation steps reach no goal
    listed = printed["failure_videos"]
    assert [(v["route_index"], v["termination"], v["collision_manner"]) for v in listed] == [
        (r["route_index"], r["termination"], r["collision_manner"]) for r in failed
    ]
    assert all(v["same_as_evaluated"] and Path(v["video"]).parent == videos for v in listed)
    before = {path.name: path.read_bytes() for path in videos.iterdir()}
    assert len(before) == len(failed)

    assert main([*argv, "--out", str(tmp_path / "b")]) == 2
    assert "exists: pass --force" in capsys.readouterr().err
    assert {path.name: path.read_bytes() for path in videos.iterdir()} == before
    assert not (tmp_path / "b").exists()


def test_drive_shows_a_trained_checkpoint_driving(run_dir, tmp_path, capsys):
    """`vlmrl drive RUN --video`: the run's map by default, the checkpoint's deterministic actions (the
    same episode as a loop over the env with the loaded model), and a video of it."""
    from vlmrl.rl.checkpoints import load_policy_model
    from vlmrl.worlds import make_env

    video = tmp_path / "policy.gif"
    argv = ["drive", str(run_dir), "--start", "2", "--goal", "5", "--traffic", "empty", "--video", str(video)]
    assert main([*argv, "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["summary"]["policy"]["which"] == "last" and video.stat().st_size > 0
    model = load_policy_model(run_dir / "last" / "model.zip", "sac")
    env = make_env("grid_small", "empty", eval_mode=True, seed=0, routes="eval")
    obs, _ = env.reset(options={"route": (2, 5)})
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(model.predict(obs, deterministic=True)[0])
        done = terminated or truncated
    env.close()
    (episode,) = printed["episodes"]
    assert episode["termination"] == info["termination"]
    assert episode["distance_m"] == round(float(info["state"].distance_driven_m), 2)
    assert episode["time_s"] == round(float(env.snapshot.time_s), 2)


def test_drive_refuses_a_checkpoint_and_a_policy_together(run_dir, capsys):
    assert main(["drive", str(run_dir), "--policy", "random"]) == 2
    assert "not both" in capsys.readouterr().err


@pytest.fixture(scope="module")
def lights_run(tmp_path_factory) -> Path:
    """A tiny run trained with env.traffic_lights=observe and walkers (a BEV channel more each) and a
    BEV drawn by coverage (the same shape) on grid_small."""
    run = tmp_path_factory.mktemp("runs") / "chen-lights"
    argv = ["train", "--config", "chen_sac", "--steps", "200", "--run-dir", str(run), "--no-progress"]
    for item in [*TINY_SAC, "env.traffic_lights=observe", "env.pedestrians=3", "env.bev_coverage=true"]:
        argv += ["--set", item]
    assert main(argv) == 0
    return run


def test_a_run_trained_with_lights_and_walkers_is_evaluated_and_driven_with_them(
    lights_run, tmp_path, capsys
):
    """Training, eval, its reward trace and drive all build the run's env: the checkpoint fits it without
    any flag."""
    assert (
        main(
            [
                "eval",
                str(lights_run),
                "--only-routes",
                "2",
                "--traffic",
                "empty",
                "--max-steps",
                "60",
                "--no-progress",
                "--json",
            ]
        )
        == 0
    )
    document = json.loads((lights_run / "eval" / "eval.json").read_text())
    assert document["settings"]["traffic_lights"] == "observe" and document["settings"]["pedestrians"] == 3
    assert document["settings"]["bev_coverage"] is True
    assert "red_light" not in document["driving_score"]["not_measured"]
    report = tmp_path / "report"
    argv = [
        "report",
        str(lights_run),
        "-o",
        str(report),
        "--traces",
        "1",
        "--bootstrap-reps",
        "500",
        "--quiet",
    ]
    assert main(argv) == 0
    (trace,) = (report / "traces").glob("*.csv")  # the evaluated episode rerun in the env it was driven in
    assert len(trace.read_text().splitlines()) - 1 == document["records"][0]["steps"]
    capsys.readouterr()
    assert (
        main(["drive", str(lights_run), "--start", "2", "--goal", "5", "--traffic", "empty", "--json"]) == 0
    )
    assert json.loads(capsys.readouterr().out)["summary"]["policy"]["which"] == "last"
    assert (
        main(["eval", str(lights_run), "--traffic-lights", "off", "--out", str(tmp_path), "--no-progress"])
        == 2
    )
    assert "observation" in capsys.readouterr().err


def test_a_checkpoint_without_lights_drives_a_scenario_whose_lights_cycle(run_dir, tmp_path, capsys):
    """red_light_runner's world runs its lights; the ego keeps the observation it was trained with."""
    out = tmp_path / "scenario"
    argv = ["eval", str(run_dir), "--scenarios", "red_light_runner", "--max-steps", "90", "--out", str(out)]
    assert main([*argv, "--no-progress", "--json"]) == 0
    document = json.loads((out / "eval.json").read_text())
    assert document["settings"]["traffic_lights"] == "off" and document["scenarios"]


def test_a_checkpoint_acts_every_action_repeat_steps_and_holds_its_action(run_dir):
    """What evaluation, drive and the reward traces run: the model decides on world steps 0, 3, 6, ... and
    its action is held in between, as `algo.action_repeat` 3 held it in training."""
    from vlmrl.rl.checkpoints import checkpoint_actor, load_policy_model
    from vlmrl.worlds import make_env

    model = load_policy_model(run_dir / "last" / "model.zip", "sac")
    env = make_env("grid_small", "regular", seed=0)
    obs, _ = env.reset(seed=0)
    act = checkpoint_actor(model, 3)
    decided, taken = [], []
    for step in range(7):
        if step % 3 == 0:
            decided.append(model.predict(obs, deterministic=True)[0])
        taken.append(act(env, obs))
        obs = env.step(np.array([0.3 * (step % 2), 0.8], dtype=np.float32))[0]
    env.close()
    expected = [decided[step // 3] for step in range(7)]
    np.testing.assert_array_equal(np.array(taken), np.array(expected))
    assert not np.array_equal(decided[0], decided[1])  # the observations differed: a held action shows


def test_a_run_trained_with_action_repeat_is_evaluated_with_it(tmp_path, capsys):
    run = tmp_path / "repeat"
    argv = ["train", "--config", "chen_sac", "--steps", "160", "--run-dir", str(run), "--no-progress"]
    for item in [*TINY_SAC, "algo.action_repeat=2"]:
        argv += ["--set", item]
    assert main(argv) == 0
    assert main(["eval", str(run), *TWO_ROUTES, "--json"]) == 0
    document = json.loads((run / "eval" / "eval.json").read_text())
    assert document["config"]["algo"]["action_repeat"] == 2
    assert [r["route_index"] for r in document["records"]] == [2, 5]


def draws_coverage(env) -> bool:
    """Whether an env's BEV draws boxes by coverage: the ego's edges (3.8 px from its centre) then take
    values between 0 and 255."""
    from vlmrl.render.bev import EGO_CHANNEL

    obs, _ = env.reset(seed=0)
    return not set(np.unique(obs["bev"][EGO_CHANNEL])) <= {0, 255}


def test_validation_and_scenario_episodes_draw_the_runs_bev(lights_run):
    """env.bev_coverage does not change the observation's shape, so no space check would catch an env
    built without it: training, validation and scenario episodes all draw the run's BEV."""
    from vlmrl.config import load_config
    from vlmrl.eval.protocol import EpisodeRunner, PolicySpec, map_routes, plan_tasks
    from vlmrl.eval.scenarios import plan_scenario_tasks
    from vlmrl.eval.validation import validation_settings
    from vlmrl.rl.envs import build_env

    config = load_config(str(lights_run / "config.yaml"))
    settings = validation_settings(config)
    tasks = plan_tasks(settings, map_routes(settings))
    scenario_tasks, _ = plan_scenario_tasks(("queue_ahead",), settings, traffic_given=True)
    assert draws_coverage(build_env(config, seed=0, with_frames=False))  # the training env
    runner = EpisodeRunner(PolicySpec("autopilot"))
    for task in (tasks[0], scenario_tasks[0]):
        assert task.bev_coverage and draws_coverage(runner.env(task))
    plain = EpisodeRunner(PolicySpec("autopilot")).env(dataclasses.replace(tasks[0], bev_coverage=False))
    assert not draws_coverage(plain)
