"""Issue 15, classes 1, 2, 3 and 7: every bad input is one line on stderr and exit 2, found before any work,
with every file left as it was (checked by checksum over the whole temporary folder)."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from vlmrl.cli import main
from vlmrl.config import load_config
from vlmrl.maps.generate import town_xodr

UNWRITABLE_FOLDER = Path("/proc/vlmrl-no-such-folder")  # /proc refuses new entries, even to root


def snapshot(folder: Path) -> dict[str, str]:
    """sha256 of every file under `folder` (and the folders as empty entries), by relative path."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
        for p in sorted(folder.rglob("*"))
    }


def cli(argv: list[str], capsys) -> tuple[int, str, str]:
    """Run `vlmrl argv` in this process: (exit code, stdout, stderr); argparse's own exits count too."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(code: int, err: str, expected: str) -> None:
    assert code == 2, err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert "Traceback" not in err and expected in err, err


@pytest.fixture
def workspace(tmp_path: Path) -> Path:
    """A user's folder: a plain file, an image, a folder of their own and a model folder already trained."""
    (tmp_path / "notes.txt").write_text("a user's file\n")
    iio.imwrite(tmp_path / "frame.png", np.full((32, 32, 3), 90, dtype=np.uint8))
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "grid_small.xodr").write_text("<OpenDRIVE><!-- the user's own --></OpenDRIVE>\n")
    (tmp_path / "figure.png").write_bytes(b"not really a png, but the user's")
    (tmp_path / "video.gif").write_bytes(b"the user's gif")
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "open_clip_config.json").write_text("{}\n")
    return tmp_path


# Class 1: output paths that cannot be written, refused before any work. `OUT` is replaced by the path.
DIR_OUTPUTS = [
    ["maps", "generate", "--out", "OUT"],
    ["vlm", "train-sandbox", "--steps", "1", "--out", "OUT"],
    ["eval", "--policy", "autopilot", "--traffic", "empty", "--only-routes", "0", "--out", "OUT"],
    ["experiment", "main", "--steps", "10", "--dry-run", "--out", "OUT"],
    ["train", "--config", "chen_sac", "--steps", "10", "--run-dir", "OUT"],
    ["bench", "learn", "--config", "chen_sac", "--minutes", "1", "--run-dir", "OUT"],
]
FILE_OUTPUTS = [
    (["maps", "render", "grid_small", "-o", "OUT"], ".png"),
    (["drive", "--map", "grid_small", "--traffic", "empty", "--video", "OUT"], ".gif"),
    (["vlm", "score", "WORK/frame.png", "--device", "cpu", "--plot", "OUT"], ".png"),
]


def unwritable_cases(workspace: Path):
    """(argv, the expected words) for each output flag under each kind of unwritable place."""
    for argv in DIR_OUTPUTS:
        yield argv, workspace / "notes.txt", "is a file: give a folder"
        yield argv, workspace / "notes.txt" / "sub", "notes.txt is a file, not a folder"
        yield argv, UNWRITABLE_FOLDER / "sub", "/proc is not writable"
    for argv, suffix in FILE_OUTPUTS:
        yield argv, workspace / "folder", "is a folder: give a file name"
        yield argv, workspace / "notes.txt" / f"x{suffix}", "notes.txt is a file, not a folder"
        yield argv, UNWRITABLE_FOLDER / f"x{suffix}", "/proc is not writable"


def test_class1_unwritable_outputs_are_refused_before_any_work(workspace, capsys):
    before = snapshot(workspace)
    for argv, out, expected in unwritable_cases(workspace):
        argv = [str(out) if a == "OUT" else a.replace("WORK", str(workspace)) for a in argv]
        code, _, err = cli(argv, capsys)
        assert_one_line_error(code, err, expected)
        assert snapshot(workspace) == before, argv


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_class1_read_only_folder(workspace, capsys):
    locked = workspace / "locked"
    locked.mkdir(mode=0o500)
    try:
        for argv, expected in (
            (["maps", "generate", "--out", str(locked / "towns")], "is not writable"),
            (["maps", "render", "grid_small", "-o", str(locked / "map.png")], "is not writable"),
        ):
            code, _, err = cli(argv, capsys)
            assert_one_line_error(code, err, expected)
        assert not any(locked.iterdir())
    finally:
        locked.chmod(0o700)


def test_class1_real_entry_point_prints_one_line_without_traceback(workspace):
    """The installed command, not just `main`: a bad output path and a bad argparse value."""
    for argv, expected in (
        (["maps", "generate", "--out", str(workspace / "notes.txt")], "is a file: give a folder"),
        (["drive", "--map", "grid_small", "--seed", "many"], "invalid int value: 'many'"),
    ):
        done = subprocess.run(
            [sys.executable, "-m", "vlmrl", *argv], capture_output=True, text=True, timeout=120
        )
        assert_one_line_error(done.returncode, done.stderr, expected)


# Class 2: a user's file is never overwritten without --force, and the path printed is the one written.
def test_class2_user_files_are_kept_without_force(workspace, capsys):
    before = snapshot(workspace)
    for argv, expected in (
        (["maps", "generate", "--out", "WORK/folder", "--names", "grid_small"], "pass --force"),
        (["maps", "render", "grid_small", "-o", "WORK/figure.png"], "exists: pass --force"),
        (["drive", "--map", "grid_small", "--video", "WORK/video.gif"], "exists: pass --force"),
        (["vlm", "score", "WORK/frame.png", "--plot", "WORK/figure.png"], "exists: pass --force"),
        (["vlm", "train-sandbox", "--steps", "1", "--out", "WORK/model"], "exists: pass --force"),
    ):
        code, _, err = cli([a.replace("WORK", str(workspace)) for a in argv], capsys)
        assert_one_line_error(code, err, expected)
    assert snapshot(workspace) == before


def test_class2_force_overwrites_and_the_written_path_is_printed(workspace, capsys):
    towns = workspace / "folder"
    code, out, _ = cli(["maps", "generate", "--out", str(towns), "--names", "grid_small", "--force"], capsys)
    assert code == 0 and out == f"wrote {towns / 'grid_small.xodr'}\n"
    assert (towns / "grid_small.xodr").read_bytes() == town_xodr("grid_small")
    # The same bytes again are no user's file: rewritten without --force.
    assert cli(["maps", "generate", "--out", str(towns), "--names", "grid_small"], capsys)[0] == 0
    image = workspace / "drawn" / "map.png"
    code, out, _ = cli(["maps", "render", "grid_small", "-o", str(image)], capsys)
    assert code == 0 and out == f"wrote {image}\n"
    assert image.read_bytes().startswith(b"\x89PNG") and sorted(os.listdir(image.parent)) == ["map.png"]


# Class 3: values the config model and the CLI check before anything runs.
BAD_VALUES = [
    (["vlm", "score", "WORK/frame.png", "--pos", ""], "--pos is empty"),
    (["vlm", "score", "WORK/frame.png", "--neg", "   "], "--neg is empty"),
    (["vlm", "score", "WORK/frame.png", "--theta-min=-inf"], "must be finite numbers"),
    (["drive", "--map", "grid_small", "--start", "3", "--goal", "3"], "give two different points"),
    (["drive", "--map", ""], "no map given"),
    (["drive", "--map", "grid_small", "--seed", "-1"], "--seed -1: a seed is a whole number from 0"),
    (["bench", "maps", "--map", "grid_small", "--seed", "-5"], "--seed -5"),
    (["train", "--seed", "-1", "--run-dir", "WORK/run"], "--seed -1"),
    (["train", "--set", "seed=-1", "--run-dir", "WORK/run"], "key 'seed'"),
    (["train", "--set", "reward.params.theta_min=-inf", "--run-dir", "WORK/run"], "must be a finite number"),
    (["train", "--set", "algo.sac.target_entropy=nan", "--run-dir", "WORK/run"], "should be a finite number"),
    (["train", "--set", "train.budget_minutes=.inf", "--run-dir", "WORK/run"], "train.budget_minutes"),
    (["train", "--set", "train.validation_seeds=[0,0]", "--run-dir", "WORK/run"], "lists a seed twice"),
    (["train", "--set", "train.validation_seeds=[]", "--run-dir", "WORK/run"], "train.validation_seeds"),
    (["train", "--minutes", "0", "--run-dir", "WORK/run"], "--minutes must be a positive number of minutes"),
    (["train", "--cpu-minutes", "inf", "--run-dir", "WORK/run"], "--cpu-minutes must be a positive number"),
    (
        ["train", "--run-dir", "WORK/run", "--resume", "--cpu-minutes", "nan"],
        "--cpu-minutes must be a positive",
    ),
    (["train", "--set", "vlm.positive_goal=", "--run-dir", "WORK/run"], "must not be empty"),
    (["train", "--set", "reward.params.negative_goal=' '", "--run-dir", "WORK/run"], "must not be empty"),
    (["train", "--set", "train.device=gpu", "--run-dir", "WORK/run"], "must be auto, cpu"),
    (["train", "--set", "algo.sac.ent_coef=-0.1", "--run-dir", "WORK/run"], "algo.sac.ent_coef"),
    (["train", "--set", "algo.sac.ent_coef_learning_rate=0", "--run-dir", "WORK/run"], "greater than 0"),
    (["train", "--set", "env.stall_time_s=0.01", "--run-dir", "WORK/run"], "env.stall_time_s"),
    (["train", "--set", "env.stall_time_s=inf", "--run-dir", "WORK/run"], "finite number"),
    (["train", "--set", "algo.cnn_channels=[8,16]", "--run-dir", "WORK/run"], "algo.cnn_channels"),
    (
        ["train", "--set", "train.labeller_queue=100000", "--run-dir", "WORK/run"],
        "train.labeller_queue (100000)",
    ),
    (["vlm", "train-sandbox", "--minutes", "nan", "--out", "WORK/m"], "positive finite number"),
    (["vlm", "train-sandbox", "--towns", "grid_small,,multilane", "--out", "WORK/m"], "empty name"),
]


def test_class3_values_are_checked_before_anything_runs(workspace, capsys):
    before = snapshot(workspace)
    for argv, expected in BAD_VALUES:
        code, _, err = cli([a.replace("WORK", str(workspace)) for a in argv], capsys)
        assert_one_line_error(code, err, expected)
    assert snapshot(workspace) == before


# Class 7: the smaller ones.
def test_class7_maps_route_info_and_bench_maps(workspace, capsys):
    for argv, expected in (
        (["maps", "route", "grid_small", "--from", "100000,100000", "--to", "3"], "m from the nearest lane"),
        (["maps", "route", "grid_small", "--from", "3", "--to", "3"], "give two different points"),
        (["maps", "info", str(workspace / "folder")], "is a folder (it holds grid_small.xodr)"),
        (["bench", "maps", "--map", "grid_small", "--pairs", "0"], "--pairs must be at least 1"),
        (["bench", "maps", "--map", "grid_small", "--repeats", "0"], "--repeats must be at least 1"),
    ):
        code, _, err = cli(argv, capsys)
        assert_one_line_error(code, err, expected)
    # A point a few metres off a lane still snaps to it.
    code, out, _ = cli(["maps", "route", "grid_small", "--from", "3", "--to", "2,3", "--json"], capsys)
    assert code == 0 and '"length_m"' in out


def test_class7_vlm_score_defaults_to_the_configs_model_and_window_and_names_openclip(capsys, tmp_path):
    frame = tmp_path / "frame.png"
    iio.imwrite(frame, np.full((224, 224, 3), 90, dtype=np.uint8))
    code, out, err = cli(["vlm", "score", str(frame), "--json"], capsys)
    assert code == 0, err
    scored, config = json.loads(out), load_config("vlm_rl")
    assert scored["model"] == config.vlm.model == "vlmrl-sandbox-followers"
    assert (scored["theta_min"], scored["theta_max"]) == (
        config.reward.params["theta_min"],
        config.reward.params["theta_max"],
    )
    code, out, _ = cli(["vlm", "score", "--help"], capsys)
    assert code == 0 and "OpenCLIP by ARCH/TAG, e.g." in " ".join(out.split())
