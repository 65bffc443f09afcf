"""`vlmrl eval` with the autopilot on grid_small: the same seed gives a byte-identical eval.json, two worker
processes give the same records in the same order as one, and the records say what happened."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vlmrl.cli import main
from vlmrl.envs.eval_routes import eval_routes, validation_routes
from vlmrl.eval.protocol import EvalSettings, PolicySpec, map_routes, plan_tasks, run_tasks
from vlmrl.maps import load_map

# Two routes, two densities, 150 steps each: a few seconds, yet traffic and the route pairs matter.
FAST = ["--maps", "grid_small", "--traffic", "empty,dense", "--only-routes", "0", "3", "--max-steps", "150"]


def evaluate(out: Path, *extra: str) -> dict:
    assert main(["eval", "--policy", "autopilot", *FAST, "--out", str(out), "--no-progress", *extra]) == 0
    return json.loads((out / "eval.json").read_text())


@pytest.fixture(scope="module")
def first(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eval") / "first"
    evaluate(out)
    return out


def test_same_seed_gives_a_byte_identical_eval_json(first, tmp_path):
    evaluate(tmp_path / "again")
    assert (tmp_path / "again" / "eval.json").read_bytes() == (first / "eval.json").read_bytes()
    timing = json.loads((tmp_path / "again" / "timing.json").read_text())
    assert timing["episodes"] == 4 and timing["wall_s"] > 0 and timing["jobs"] == 1


def test_two_jobs_give_the_records_of_one(first, tmp_path):
    evaluate(tmp_path / "parallel", "--jobs", "2")
    assert (tmp_path / "parallel" / "eval.json").read_bytes() == (first / "eval.json").read_bytes()
    assert json.loads((tmp_path / "parallel" / "timing.json").read_text())["jobs"] == 2


def test_the_document_holds_records_per_route_results_and_the_summary(first):
    document = json.loads((first / "eval.json").read_text())
    routes = eval_routes(load_map("grid_small"))
    records = document["records"]
    assert [(r["traffic"], r["route_index"]) for r in records] == [
        ("empty", 0),
        ("empty", 3),
        ("dense", 0),
        ("dense", 3),
    ]
    for record in records:
        assert (record["start"], record["goal"]) == routes[record["route_index"]]
        assert record["steps"] <= 150 and record["termination"] in ("time_limit", "collision", "route_end")
        assert 0.0 < record["route_completion"] < 1.0 and record["distance_m"] > 0.0
        assert record["seed"] == 0 and record["repeat"] == 0 and record["route_length_m"] > 100.0
    empty = [r for r in records if r["traffic"] == "empty"]
    assert all(r["termination"] == "time_limit" and r["infractions"] == ["route_timeout"] for r in empty)
    assert [(row["map"], row["traffic"]) for row in document["summary"]] == [
        ("grid_small", "empty"),
        ("grid_small", "dense"),
    ]
    assert len(document["per_route"]) == 4 and document["overall"]["episodes"] == 4
    summary = document["summary"][0]
    assert summary["SR"] == 0.0 and summary["CR"] == 0.0 and summary["ICT"] is None  # NaN -> null
    assert summary["ended_by"]["time_limit"] == 1.0
    assert summary["collisions_by_manner"]["rear_end"] == {"collisions": 0, "partner_standing": 0}
    assert all(r["collision_manner"] is None for r in empty)
    assert document["driving_score"]["coefficients"]["collisions_vehicle"] == 0.6
    assert "Leaderboard 1.0" in document["driving_score"]["version"]
    assert document["policy"] == {"kind": "autopilot", "checkpoint": None} and document["config"] is None
    assert document["versions"]["vlmrl"] and document["settings"]["max_steps"] == 150


def test_validation_routes_seeds_and_repeats_plan_every_episode():
    settings = EvalSettings(
        maps=("grid_small",), traffic=("regular",), seeds=(3, 4), episodes_per_route=2, routes="validation"
    )
    routes = map_routes(settings)
    tasks = plan_tasks(settings, routes)
    assert len(tasks) == 2 * 2 * 10
    assert [(t.start, t.goal) for t in tasks[:10]] == validation_routes(load_map("grid_small"))
    assert len({t.episode_seed for t in tasks}) == len(tasks)  # every episode its own world seed


def test_random_policy_is_seeded():
    settings = EvalSettings(maps=("grid_small",), traffic=("empty",), route_indices=(1,), max_steps=60)
    tasks = plan_tasks(settings, map_routes(settings))
    first = run_tasks(tasks, PolicySpec("random"), progress=False)
    again = run_tasks(tasks, PolicySpec("random"), progress=False)
    assert first == again and first[0].steps <= 60
