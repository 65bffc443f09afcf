"""Videos of the evaluation episodes that failed: each one driven again, deterministically, and recorded.

An evaluation episode is a pure function of its task (map, density, route, episode seed) and the policy,
so driving a failed task once more gives the same episode; the replay's record is compared with the
evaluated one, and a difference is reported, never hidden. One MP4 per episode, named after where it ran.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from vlmrl.eval.protocol import EpisodeRunner, EpisodeTask, PolicySpec
from vlmrl.metrics import RouteEpisode

VIDEO_SUFFIX = ".mp4"


def video_name(task: EpisodeTask) -> str:
    """The file name of a task's video: scenario or map, density, seed, route and repeat."""
    place = task.scenario or Path(task.map).stem
    return f"{place}_{task.traffic}_seed{task.seed}_route{task.route_index}_rep{task.repeat}{VIDEO_SUFFIX}"


def record_failures(
    tasks: list[EpisodeTask],
    records: list[RouteEpisode],
    policy: PolicySpec,
    out: Path,
    model: Any = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Drive every unsuccessful task again in this process and write its video into `out`; per video its
    path, the episode's termination (with a vehicle collision's manner) and whether the replay matched the
    evaluated record."""
    from tqdm import tqdm

    from vlmrl.envs.video import VideoWriter

    failed = [(task, record) for task, record in zip(tasks, records, strict=True) if not record.success]
    videos = []
    runner = EpisodeRunner(policy, model)
    try:
        for task, record in tqdm(
            failed, desc="failure videos", unit="ep", file=sys.stderr, disable=not progress
        ):
            label = f"route {task.route_index} seed {task.seed}"
            with VideoWriter(out / video_name(task), runner.env(task).metadata["render_fps"]) as writer:
                replay = runner.run(task, _recorder(writer, label))
            videos.append(
                {
                    "video": str(writer.path),
                    "route_index": task.route_index,
                    "seed": task.seed,
                    "termination": record.termination,
                    "collision_manner": record.collision_manner,
                    "collision_partner_standing": record.collision_partner_standing,
                    "same_as_evaluated": replay == record,
                }
            )
    finally:
        runner.close()
    return videos


def _recorder(writer, label: str):
    """The on_step hook that adds each step's panel to `writer`."""
    from vlmrl.envs.video import episode_panel

    return lambda env, obs, info: writer.add(episode_panel(env, obs, info, label))
