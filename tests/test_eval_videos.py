"""Failure videos: only the failed episodes are driven again, each one's MP4 has a frame per step, and a
replay that does not repeat its evaluated record says so; an interrupted video leaves nothing half-written."""

from __future__ import annotations

import dataclasses
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from vlmrl.envs.video import VideoWriter
from vlmrl.eval.protocol import EvalSettings, PolicySpec, map_routes, plan_tasks, run_tasks
from vlmrl.eval.videos import record_failures, video_name


def frame_count(path: str) -> int:
    capture = cv2.VideoCapture(path)
    try:
        return int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        capture.release()


def test_only_failures_are_recorded_and_a_differing_replay_is_flagged(tmp_path):
    settings = EvalSettings(maps=("grid_small",), traffic=("regular",), route_indices=(0, 3), max_steps=40)
    tasks = plan_tasks(settings, map_routes(settings))
    policy = PolicySpec("random")
    records = run_tasks(tasks, policy, progress=False)
    assert not any(r.success for r in records)  # 40 random steps never reach a goal
    shown = [dataclasses.replace(records[0], success=True), dataclasses.replace(records[1], steps=41)]

    videos = record_failures(tasks, shown, policy, tmp_path, progress=False)

    (video,) = videos  # the episode shown as a success is not driven again
    assert video["video"] == str(tmp_path / video_name(tasks[1])) and video["route_index"] == 3
    assert not video["same_as_evaluated"]  # the replay drove 40 steps, the record says 41
    assert frame_count(video["video"]) == records[1].steps
    assert sorted(p.name for p in tmp_path.iterdir()) == [video_name(tasks[1])]
    assert record_failures(tasks, records, policy, tmp_path / "again", progress=False)[1]["same_as_evaluated"]


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_an_interrupted_video_leaves_no_partial_file_and_an_old_video_as_it_was(tmp_path, suffix):
    path = tmp_path / f"episode{suffix}"
    frames = [np.full((32, 48, 3), value, np.uint8) for value in (0, 80, 160, 240)]
    with VideoWriter(path, fps=15) as writer:
        for frame in frames:
            writer.add(frame)
    whole = path.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]

    with pytest.raises(KeyboardInterrupt), VideoWriter(path, fps=15) as writer:
        writer.add(frames[0])
        raise KeyboardInterrupt  # Ctrl-C in the middle of an episode
    assert path.read_bytes() == whole and sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    if suffix == ".mp4":
        assert frame_count(str(path)) == len(frames)


def test_a_drive_stopped_by_sigterm_leaves_no_partial_video(tmp_path):
    """`vlmrl drive --video` stopped by SIGTERM (a scheduler's stop) mid-episode exits 143 after the same
    clean-up as Ctrl-C: neither the video nor its partial file is left behind. (SIGINT is not sent: a
    pytest started in the background passes an ignored SIGINT on to its children.)"""
    video = tmp_path / "drive.mp4"
    drive = ["drive", "--map", "grid_small", "--episodes", "3", "--video", str(video)]
    process = subprocess.Popen(
        [sys.executable, "-m", "vlmrl", *drive],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob("*.partial.mp4")):
        assert process.poll() is None and time.monotonic() < deadline, process.stderr
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 143, err
    assert "interrupted" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []
