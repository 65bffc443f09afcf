"""`vlmrl report` end to end on two real tiny runs (VLM-RL with the offline VLM, and Chen-SAC), each
trained for 200 steps and evaluated on one test route through `vlmrl eval`: the tables (Markdown and
CSV) hold the right rows and the eval.json values, the PNGs decode, every link of index.md resolves, the
reward traces rerun the evaluated episode; bad inputs exit 2 and write nothing."""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vlmrl.cli import main
from vlmrl.config import load_config

TINY_SAC = [
    "algo.sac.learning_starts=50",
    "algo.sac.train_freq=16",
    "algo.sac.gradient_steps=2",
    "algo.sac.batch_size=16",
    "algo.sac.buffer_size=1000",
    "algo.sac.log_std_init=0",  # exploring actions: training episodes end within a few hundred steps
    "algo.net_arch=[32,32]",
    "algo.features_dim=16",
    "algo.cnn_channels=[4,4,4,4,4,4]",
    "train.checkpoint_every=100",
    "train.log_every=25",
    "train.validate_every=100",
    "train.validation_routes=1",
    "train.validation_seeds=[0]",
    "train.metrics_window=10",
    "train.labeller_queue=64",
]
ONE_ROUTE = ["--only-routes", "0", "--traffic", "regular", "--max-steps", "200", "--no-progress"]
RUNS = {"vlm": ("vlm_rl", "VLM-RL"), "chen": ("chen_sac", "Chen-SAC")}
FAST = ["--bootstrap-reps", "500", "--quiet"]


@pytest.fixture(scope="module")
def suite(tmp_path_factory) -> Path:
    """A suite folder with two trained and evaluated runs (and a stray folder that is not a run)."""
    root = tmp_path_factory.mktemp("suite")
    for folder, (config, _) in RUNS.items():
        argv = ["train", "--config", config, "--steps", "200", "--seed", "0", "--run-dir", str(root / folder)]
        for item in TINY_SAC:
            argv += ["--set", item]
        assert main([*argv, "--no-progress"]) == 0
        assert main(["eval", str(root / folder), *ONE_ROUTE]) == 0
    (root / "notes").mkdir()  # not a run: a suite skips it
    return root


@pytest.fixture(scope="module")
def report(suite, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report") / "out"
    assert main(["report", str(suite), "-o", str(out), *FAST]) == 0
    return out


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def overall(run: Path) -> dict:
    return json.loads((run / "eval" / "eval.json").read_text())["overall"]


def test_tables_have_a_row_per_method_with_the_eval_values(suite, report):
    for name in ("training", "test", "test_by_traffic", "iqm"):
        assert (report / f"{name}.md").stat().st_size > 0 and (report / f"{name}.csv").stat().st_size > 0
    training = read_csv(report / "training.csv")
    assert sorted(row["method"] for row in training) == ["Chen-SAC", "VLM-RL"]
    assert all(row["runs"] == "1" and row["seeds"] == "0" for row in training)
    assert all(float(row["steps_mean"]) >= 200 for row in training)

    test = {row["method"]: row for row in read_csv(report / "test.csv")}
    for folder, (config, label) in RUNS.items():
        expected = overall(suite / folder)
        row = test[label]
        assert row["config"] == config and row["SR_n"] == "1" and row["episodes_mean"] == "1"
        for key in ("SR", "RC", "TD", "AS", "CS", "CR", "DS"):
            assert float(row[f"{key}_mean"]) == pytest.approx(expected[key], rel=1e-5, abs=1e-9)
        assert row["SR_std"] == ""  # one seed: no std
    by_traffic = read_csv(report / "test_by_traffic.csv")
    assert {(r["method"], r["map"], r["traffic"]) for r in by_traffic} == {
        ("VLM-RL", "grid_small", "regular"),
        ("Chen-SAC", "grid_small", "regular"),
    }

    markdown = (report / "test.md").read_text()
    assert "| SR ↑ | RC ↑ | TD (m) ↑ | AS (km/h) ↑ | CS (km/h) ↓ |" in markdown
    assert re.search(r"^\| Chen-SAC \| chen_sac \| 1 \| 0 \|", markdown, re.M)
    assert "AS (km/h) ↑ | RC (routes) ↑ | TD (m) ↑" in (report / "training.md").read_text()

    iqm = {row["method"]: row for row in read_csv(report / "iqm.csv")}
    for _, label in RUNS.values():
        row = iqm[label]
        assert row["runs"] == "1" and row["tasks"] == "grid_small/regular"
        low, mid, high = (float(row[k]) for k in ("RC_ci_low", "RC_iqm", "RC_ci_high"))
        assert low == pytest.approx(mid) == pytest.approx(high)  # one run: the interval is a point
    assert float(iqm["Chen-SAC"]["RC_iqm"]) == pytest.approx(overall(suite / "chen")["RC"], abs=1e-6)


def test_figures_decode_and_index_links_resolve(report):
    import matplotlib.image

    pngs = sorted(report.rglob("*.png"))
    names = {p.relative_to(report).as_posix() for p in pngs}
    assert {"curves_steps.png", "curves_minutes.png", "iqm.png", "collisions_by_manner.png"} <= names
    assert len([n for n in names if n.startswith("traces/")]) == 2
    for png in pngs:
        image = matplotlib.image.imread(png)
        assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 400
        assert float(np.std(image[..., :3])) > 0.01  # not a blank canvas

    index = (report / "index.md").read_text()
    links = re.findall(r"\]\(([^)]+)\)", index)
    for link in links:
        assert (report / link).exists(), link
    for name in (
        "training.md",
        "training.csv",
        "test.md",
        "test.csv",
        "iqm.md",
        "curves_steps.png",
        "collisions_by_manner.png",
        "runs.csv",
    ):
        assert name in links
    assert sum(link.endswith("eval.json") for link in links) == 2
    assert "## Reward traces" in index and "## Learning curves" in index


def test_traces_rerun_the_evaluated_episode(suite, report):
    traces = {p.stem: read_csv(p) for p in (report / "traces").glob("*.csv")}
    assert set(traces) == {"VLM-RL_seed0_route0", "Chen-SAC_seed0_route0"}
    for folder, (_, label) in RUNS.items():
        record = json.loads((suite / folder / "eval" / "eval.json").read_text())["records"][0]
        rows = traces[f"{label}_seed0_route0"]
        assert len(rows) == record["steps"]  # the same episode as eval.json's, step for step
        speeds = np.array([float(r["speed_kmh"]) for r in rows])
        assert np.mean(speeds) == pytest.approx(record["average_speed_kmh"], rel=1e-4, abs=1e-6)
    vlm = traces["VLM-RL_seed0_route0"]
    assert {"sim_positive", "sim_negative", "score", "normalised_score", "reward"} <= set(vlm[0])
    pos, neg, score, norm = (
        np.array([float(r[k]) for r in vlm])
        for k in ("sim_positive", "sim_negative", "score", "normalised_score")
    )
    assert np.allclose(score, 0.5 * pos - 0.5 * neg, atol=1e-5)  # Eq. 7 with alpha = 0.5
    params = load_config("vlm_rl").reward.params  # Eq. 10 with vlm_rl.yaml's thresholds
    low, high = params["theta_min"], params["theta_max"]
    assert np.allclose(norm, np.clip((score - low) / (high - low), 0, 1), atol=1e-4)
    assert "sim_positive" not in traces["Chen-SAC_seed0_route0"][0]
    for config, label in RUNS.values():  # the critic's expectation beside what the episode paid
        rows = traces[f"{label}_seed0_route0"]
        reward, value, paid = (
            np.array([float(r[k]) for r in rows]) for k in ("reward", "value", "return_to_go")
        )
        gamma = load_config(config).algo.gamma
        assert np.allclose(paid[:-1], reward[:-1] + gamma * paid[1:], rtol=1e-4, atol=1e-4)
        assert paid[-1] == pytest.approx(reward[-1], rel=1e-4)
        assert np.isfinite(value).all() and np.ptp(value) > 0
    assert "ended by" in (report / "index.md").read_text()


def test_run_folders_given_directly_and_force(suite, report, tmp_path):
    out = tmp_path / "direct"
    assert (
        main(["report", str(suite / "chen"), str(suite / "vlm"), "-o", str(out), "--traces", "0", *FAST]) == 0
    )
    assert [r["method"] for r in read_csv(out / "test.csv")] == ["Chen-SAC", "VLM-RL"]  # input order
    assert not (out / "traces").exists()
    assert main(["report", str(suite / "vlm"), "-o", str(out), "--traces", "0", *FAST]) == 2  # not empty
    assert main(["report", str(suite / "vlm"), "-o", str(out), "--traces", "0", "--force", *FAST]) == 0
    assert [r["method"] for r in read_csv(out / "test.csv")] == ["VLM-RL"]


@pytest.mark.parametrize(
    "case",
    ["missing", "a file", "no runs", "existing output", "output under a file", "unwritable", "inside a run"],
)
def test_bad_input_exits_2_and_writes_nothing(case, suite, tmp_path, capsys):
    inputs, out = [str(suite)], tmp_path / "out"
    if case == "missing":
        inputs = [str(tmp_path / "nowhere")]
    elif case == "a file":
        inputs = [str(suite / "chen" / "progress.csv")]
    elif case == "no runs":
        (tmp_path / "empty").mkdir()
        inputs = [str(tmp_path / "empty")]
    elif case == "existing output":
        out.mkdir()
        (out / "keep.txt").write_text("mine")
    elif case == "output under a file":
        (tmp_path / "file").write_text("")
        out = tmp_path / "file" / "out"
    elif case == "unwritable":
        out = Path("/proc/vlmrl-report-test")  # refused even to root
    elif case == "inside a run":
        out = suite / "chen" / "report"
    before = sorted(tmp_path.rglob("*"))
    assert main(["report", *inputs, "-o", str(out), *FAST]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("vlmrl: error: ") and "\n" not in error
    assert sorted(tmp_path.rglob("*")) == before
    assert not (suite / "chen" / "report").exists()
    if case == "existing output":
        assert "--force" in error and (out / "keep.txt").read_text() == "mine"


def test_the_command_line_prints_one_line_and_exits_2(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "vlmrl", "report", str(tmp_path / "nowhere"), "-o", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "not found" in result.stderr
    assert not (tmp_path / "out").exists()
