"""`vlmrl drive`: JSON results, videos, and one-line errors (exit 2) for bad input."""

from __future__ import annotations

import json

import pytest
from conftest import shared_map_path

from vlmrl.cli import main
from vlmrl.maps import load_map, plan_route


@pytest.fixture(scope="module")
def town02() -> str:
    return str(shared_map_path("Town02"))


@pytest.fixture(scope="module")
def short_pair(town02) -> tuple[int, int]:
    graph = load_map(town02)
    n = len(graph.spawn_points)
    for start in range(n):
        for goal in range(n):
            if goal != start and 40.0 <= plan_route(graph, start, goal).length_m <= 90.0:
                return start, goal
    raise AssertionError("no short route")


def test_drive_json_reports_episodes_and_summary(town02, short_pair, capsys):
    start, goal = short_pair
    argv = ["drive", "--map", town02, "--traffic", "empty", "--start", str(start), "--goal", str(goal)]
    assert main([*argv, "--episodes", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result["episodes"]) == 2
    for episode in result["episodes"]:
        assert set(episode) >= {
            "success",
            "collided",
            "collision_kind",
            "distance_m",
            "routes_completed",
            "termination",
        }
        assert episode["success"] and episode["termination"] == "route_end" and not episode["collided"]
        assert episode["route"] == [start, goal] and episode["distance_m"] > 30.0
    assert result["summary"]["success_rate"] == 1.0 and result["summary"]["collision_rate"] == 0.0


def test_drive_random_policy_on_random_routes(town02, capsys):
    argv = ["drive", "--map", town02, "--policy", "random", "--routes", "random", "--seed", "3", "--json"]
    assert main(argv) == 0
    (episode,) = json.loads(capsys.readouterr().out)["episodes"]
    assert episode["termination"] in {"collision", "stalled", "route_end"}
    assert episode["collided"] == (episode["termination"] == "collision")


@pytest.mark.parametrize("suffix", ["gif", "mp4"])
def test_drive_records_a_video(town02, short_pair, tmp_path, suffix, capsys):
    out = tmp_path / f"drive.{suffix}"
    start, goal = short_pair
    argv = ["drive", "--map", town02, "--traffic", "regular", "--routes", "random"]
    assert main([*argv, "--start", str(start), "--goal", str(goal), "--video", str(out)]) == 0
    assert out.stat().st_size > 1000
    if suffix == "gif":
        import imageio.v3 as iio

        frames = iio.imread(out)
        assert frames.shape[1:3] == (260, 448)  # BEV and VLM frame side by side (RGB or RGBA)
    assert "success rate" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--map", "no_such_town"], "unknown map"),
        (["--policy", "expert"], "unknown policy"),
        (["--traffic", "heavy"], "unknown traffic density"),
        (["--routes", "all"], "unknown route source"),
        (["--start", "0", "--goal", "9999"], "out of range"),
        (["--start", "3"], "--start and --goal together"),
        (["--video", "out.avi"], ".mp4 or .gif"),
        (["--traffic-lights", "sometimes"], "unknown --traffic-lights"),
        (["--pedestrians", "-1"], "--pedestrians must be in"),
        (["--checkpoint", "best"], "give the run folder too"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(town02, extra, message, capsys):
    argv = ["drive", "--map", town02, *extra] if extra[0] != "--map" else ["drive", *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vlmrl: error:") and message in err and len(err.splitlines()) == 1
