"""Writing episode videos: .mp4 through OpenCV's FFmpeg backend, .gif through imageio (every 3rd frame);
`episode_panel` is one frame of them (BEV masks | VLM frame | a caption of speed, time and events)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from vlmrl.core.errors import UserError
from vlmrl.core.files import check_output_file
from vlmrl.render.panel import video_panel

GIF_STRIDE = 3  # a gif keeps every 3rd frame (5 fps) so that it stays small
VIDEO_SUFFIXES = (".mp4", ".gif")


def check_video_path(path: str, force: bool = False) -> Path:
    """The output path if a video can be written there (.mp4 or .gif; an existing file only with `force`)."""
    return check_output_file(Path(path), "--video", force, VIDEO_SUFFIXES)


class VideoWriter:
    """Collects RGB frames (H,W,3) uint8 and writes them at `fps` into a partial file beside `path`, which
    becomes `path` only when the writer closes cleanly: use it as `with VideoWriter(...) as writer`, so an
    interrupted episode leaves no truncated video and an existing one is replaced only by a whole one."""

    def __init__(self, path: Path, fps: float) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.fps = fps
        self._partial = path.with_name(f"{path.stem}.partial{path.suffix}")
        self._mp4: cv2.VideoWriter | None = None
        self._gif_frames: list[np.ndarray] = []
        self._count = 0

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, kind, error, traceback) -> None:
        if kind is None:
            self.close()
        else:
            self.discard()

    def add(self, rgb: np.ndarray) -> None:
        """Append one RGB frame (a GIF keeps every GIF_STRIDE-th frame)."""
        if self.path.suffix.lower() == ".gif":
            if self._count % GIF_STRIDE == 0:
                self._gif_frames.append(rgb.copy())
        else:
            if self._mp4 is None:
                height, width = rgb.shape[:2]
                fourcc = cv2.VideoWriter.fourcc(*"mp4v")
                self._mp4 = cv2.VideoWriter(str(self._partial), fourcc, self.fps, (width, height))
                if not self._mp4.isOpened():
                    raise UserError(
                        f"cannot write video {self.path}: OpenCV has no MP4 encoder here; use a .gif path"
                    )
            self._mp4.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        self._count += 1

    def close(self) -> None:
        """Finish the video and move it onto `path`."""
        if self._mp4 is not None:
            self._mp4.release()
        elif self._gif_frames:
            import imageio.v3 as iio

            iio.imwrite(
                self._partial, np.stack(self._gif_frames), duration=1000.0 * GIF_STRIDE / self.fps, loop=0
            )
        if self._partial.exists():
            os.replace(self._partial, self.path)

    def discard(self) -> None:
        """Drop what was written so far; `path` is left as it was."""
        if self._mp4 is not None:
            self._mp4.release()
        self._partial.unlink(missing_ok=True)


def episode_panel(env, obs: dict, info: dict, label: str) -> np.ndarray:
    """The video frame of the step just taken: its BEV masks, the env's VLM frame and a caption that
    starts with `label` (e.g. "ep 0"), red-flagged on a collision."""
    state = info["state"]
    text = (  # fields apart by two spaces, which is where a long caption wraps
        f"{label}  t {env.snapshot.time_s:.1f}s  {float(state.speed_kmh):.1f} km/h  "
        f"route {float(state.route_progress) * 100:.0f}%  {float(state.distance_driven_m):.0f} m"
    )
    if bool(state.collided):
        text += "  COLLISION"
    if "termination" in info:
        text += f"  end: {info['termination']}"
    return video_panel(obs["bev"], env.vlm_frame(), text, bool(state.collided))
