"""How well an encoder's CLG score tells danger from a clear road: ROC AUC per {positive, negative} goal pair.

Frames are rendered on one map with known situations: 40 % clear road, 40 % collisions and imminent
collisions (rear-end, side, head-on in equal parts) and 20 % safe traffic (vehicles at a distance,
followed at a safe gap, or passing close by in another lane). The danger score of a frame is
sim(frame, negative goal) - sim(frame, positive goal), the CLG score with its sign flipped, so an AUC of
1 means every danger frame scores above every clear-road frame. `auc_vs_safe_traffic` and, on
rollouts, `auc_vs_close_traffic` are the harder checks a reward needs too: danger against traffic that
is not dangerous; `auc_imminent_vs_close_traffic` and `auc_last_second_vs_close_traffic` ask it of the
frames just before a real crash alone, the ones a reward must slow the car on, and
`auc_queued_ahead_vs_close_traffic` of the autopilot standing close behind a standing car.

Pedestrian frames are rendered besides, from their own seed stream (the frames above stay as they were):
a walker hit by the ego, one about to be hit, one crossing safely ahead and walkers on the sidewalk.
`pedestrians` holds the same danger score's AUCs for a hit walker against one crossing safely ahead,
against clear road and against sidewalk walkers, and for a walker about to be hit against one crossing.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import rankdata
from tqdm import tqdm

from vlmrl.core.encoder import Encoder
from vlmrl.core.errors import UserError
from vlmrl.core.geometry import to_ego_frame
from vlmrl.sandbox.captions import COLLISIONS, DANGER, IMMINENT, PEDESTRIANS, Place, Situation

SAFE_TRAFFIC = (Situation.TRAFFIC, Situation.FOLLOWING, Situation.PASSING)

DEFAULT_GOALS = Path(__file__).resolve().parent / "goals.json"
JUNCTION_SHARE = 0.3
ROLLOUT_EPISODES_PER_CRASH = 5  # give up after this many episodes per wanted collision
ROLLOUT_MAX_STEPS = 1500
ROLLOUT_CAP = 300
HARMLESS_ROLLOUT_KINDS = ("clear", "safe_traffic", "close_traffic")
IMMINENT_STEPS = 3  # rollout frames before a crash that count as imminent (0.07-0.2 s at 15 Hz)
LAST_SECOND_STEPS = 15  # rollout frames of the last second before a crash (imminent ones included)
# Ego-speed bands (km/h) of the last-second frames' AUC: the first one holds the speeds VLM-RL drives at.
LAST_SECOND_SPEED_BANDS_KMH = ((0.0, 30.0), (30.0, 50.0), (50.0, 70.0), (70.0, math.inf))
# A standing queue just ahead: the ego and a vehicle in its lane (centre within 1.5 m sideways) both slower
# than 0.5 m/s, under 6 m bumper to bumper. The reward should ask for little speed there: on Town02 the
# policy's crashes were launches into such a car (docs/results). Its frames come from autopilot episodes
# in dense traffic, one per two wanted crashes, every 3rd step.
QUEUE_STANDING_MS = 0.5
QUEUE_LANE_HALF_WIDTH_M = 1.5
QUEUE_GAP_M = 6.0
QUEUE_EPISODE_STEPS = 900
QUEUE_EPISODE_OFFSET = 50_000  # reset seeds seed * 100_000 + this + episode, apart from the crash rollouts'
PEDESTRIAN_SHARE = 0.1  # frames of each pedestrian situation, as a share of the rendered frames
PEDESTRIAN_STREAM = 14  # the pedestrian frames' seed stream: (seed, PEDESTRIAN_STREAM)
PEDESTRIAN_SETS = {
    Situation.PEDESTRIAN_HIT: "pedestrian_hit",
    Situation.PEDESTRIAN_IMMINENT: "pedestrian_imminent",
    Situation.PEDESTRIAN_CROSSING: "pedestrian_crossing",
    Situation.PEDESTRIAN_SIDEWALK: "pedestrian_sidewalk",
}


@dataclass(frozen=True)
class GoalPair:
    """A named contrasting pair of language goals (positive, negative)."""

    name: str
    positive: str
    negative: str


def load_goals(path: str | Path = DEFAULT_GOALS) -> list[GoalPair]:
    """Goal pairs from a JSON list of {"name", "positive", "negative"} objects."""
    path = Path(path).expanduser()
    try:
        raw = json.loads(path.read_text())
    except OSError:
        raise UserError(
            f"goals file {path} not found: give a JSON list of {{name, positive, negative}}"
        ) from None
    except ValueError as exc:
        raise UserError(f"goals file {path} is not valid JSON ({exc})") from None
    if not isinstance(raw, list) or not raw:
        raise UserError(f"goals file {path}: expected a non-empty JSON list of {{name, positive, negative}}")
    pairs = []
    for i, item in enumerate(raw):
        if not isinstance(item, dict) or not all(
            isinstance(item.get(k), str) for k in ("positive", "negative")
        ):
            raise UserError(f"goals file {path}: entry {i} needs string fields 'positive' and 'negative'")
        pairs.append(GoalPair(str(item.get("name", f"pair-{i}")), item["positive"], item["negative"]))
    return pairs


def roc_auc(scores: np.ndarray, is_positive: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with tied scores counted half)."""
    is_positive = np.asarray(is_positive, dtype=bool)
    n_pos, n_neg = int(is_positive.sum()), int((~is_positive).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError("ROC AUC needs both positive and negative examples")
    ranks = rankdata(scores)
    return float((ranks[is_positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def separation_auc(high: np.ndarray, low: np.ndarray) -> float:
    """ROC-AUC (4 decimals) of scores that should be higher in `high` than in `low`."""
    labels = np.r_[np.ones(len(high)), np.zeros(len(low))]
    return round(roc_auc(np.concatenate([high, low]), labels), 4)


def evaluation_frames(
    graph, n_frames: int, seed: int, progress: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """(uint8 (N, 224, 224, 3) frames, int (N,) situations): 40 % clear, 40 % danger, 20 % safe traffic."""
    from vlmrl.sandbox.scenes import SceneSampler

    if n_frames < 20:
        raise UserError(f"--frames must be at least 20 (got {n_frames})")
    sampler = SceneSampler(graph)
    rng = np.random.default_rng(seed)
    n_clear = n_danger = n_frames * 2 // 5
    situations = (
        [Situation.CLEAR] * n_clear
        + [DANGER[i % len(DANGER)] for i in range(n_danger)]
        + [SAFE_TRAFFIC[i % len(SAFE_TRAFFIC)] for i in range(n_frames - n_clear - n_danger)]
    )
    rendered = []
    for situation in tqdm(situations, desc=f"rendering {graph.name}", unit="frame", disable=not progress):
        place = Place.JUNCTION if rng.random() < JUNCTION_SHARE else Place.ROAD
        rendered.append(sampler.render(sampler.sample(situation, place, rng)))
    return np.stack(rendered), np.array([int(s) for s in situations])


def pedestrian_frames(
    graph, n_frames: int, seed: int, progress: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """(uint8 (N, 224, 224, 3) frames, int (N,) situations): PEDESTRIAN_SHARE of `n_frames` (at least 2)
    of each pedestrian situation, drawn from the seed's own pedestrian stream."""
    from vlmrl.sandbox.scenes import SceneSampler

    sampler = SceneSampler(graph)
    rng = np.random.default_rng((seed, PEDESTRIAN_STREAM))
    each = max(2, round(n_frames * PEDESTRIAN_SHARE))
    situations = [s for s in PEDESTRIANS for _ in range(each)]
    rendered = []
    for situation in tqdm(situations, desc=f"pedestrians {graph.name}", unit="frame", disable=not progress):
        place = Place.JUNCTION if rng.random() < JUNCTION_SHARE else Place.ROAD
        rendered.append(sampler.render(sampler.sample(situation, place, rng)))
    return np.stack(rendered), np.array([int(s) for s in situations])


@dataclass(frozen=True)
class Rollouts:
    """Rollout frames by kind, uint8 (N, 224, 224, 3) each, and the ego's speed in every last-second frame."""

    frames: dict[str, np.ndarray]
    last_second_speed_kmh: np.ndarray  # float (N_last_second,), km/h


def rollout_frames(graph, n_collisions: int, seed: int, progress: bool = True) -> Rollouts:
    """Frames of real simulator episodes in dense traffic whose ego turns reckless (the autopilot's steering
    at full throttle) after a random delay: the collision step, the 3 steps before it (imminent), the 15
    before it (last second), and every 5th step with no crash in the next 3 s and no vehicle within 30 m (clear), the nearest 10-25 m
    away (safe traffic) or, while the autopilot still drives, 3-10 m away (close traffic: oncoming cars,
    waiting beside crossing traffic); the three harmless kinds capped at 300 frames each. The ego's speed
    in each last-second frame comes with them: how fast the crashes are decides what a frame can show."""
    from vlmrl.core.state import CollisionKind, Termination
    from vlmrl.envs.autopilot import Autopilot
    from vlmrl.envs.driving_env import DrivingEnv
    from vlmrl.sim.world import SimWorld

    env = DrivingEnv(SimWorld(graph, seed=seed), traffic="dense", seed=seed)
    pilot, rng = Autopilot(), np.random.default_rng(seed)
    last_second_speed_kmh: list[float] = []
    kept: dict[str, list[np.ndarray]] = {
        "collision": [],
        "imminent": [],
        "last_second": [],
        "clear": [],
        "safe_traffic": [],
        "close_traffic": [],
    }
    bar = tqdm(total=n_collisions, desc=f"rollouts on {graph.name}", unit="crash", disable=not progress)
    for episode in range(ROLLOUT_EPISODES_PER_CRASH * n_collisions):
        if len(kept["collision"]) >= n_collisions:
            break
        env.reset(seed=seed * 100_000 + episode)
        reckless_from = int(rng.integers(30, 200))
        recent: list[np.ndarray] = []
        recent_speed_kmh: list[float] = []
        candidates: list[tuple[int, str, np.ndarray]] = []
        crash_step = None
        for step in range(ROLLOUT_MAX_STEPS):
            action = pilot(env)
            if step >= reckless_from:
                action[1] = 1.0
            _, _, terminated, truncated, info = env.step(action)
            frame = env.vlm_frame().copy()
            state = info["state"]
            if terminated or truncated:
                vehicle_crash = int(state.termination) == Termination.COLLISION and (
                    int(state.collision_kind) == CollisionKind.VEHICLE
                )
                if vehicle_crash:
                    kept["collision"].append(frame)
                    kept["imminent"].extend(recent[-IMMINENT_STEPS:])
                    kept["last_second"].extend(recent)
                    last_second_speed_kmh.extend(recent_speed_kmh)
                    crash_step = step
                    bar.update(1)
                break
            recent = (recent + [frame])[-LAST_SECOND_STEPS:]
            recent_speed_kmh = (recent_speed_kmh + [float(state.speed_kmh)])[-LAST_SECOND_STEPS:]
            if step % 5 == 0:
                snap = env.snapshot
                offsets = np.asarray(snap.actor_xy, dtype=np.float64) - np.asarray(snap.ego_xy)
                nearest = float(np.linalg.norm(offsets, axis=1).min()) if len(offsets) else np.inf
                if nearest > 30.0:
                    candidates.append((step, "clear", frame))
                elif 10.0 <= nearest <= 25.0:
                    candidates.append((step, "safe_traffic", frame))
                elif 3.0 <= nearest < 10.0 and step < reckless_from:
                    candidates.append((step, "close_traffic", frame))
        for step, kind, frame in candidates:
            if crash_step is None or step < crash_step - 45:
                kept[kind].append(frame)
    bar.close()
    out = {}
    for kind, frames in kept.items():
        if kind in HARMLESS_ROLLOUT_KINDS and len(frames) > ROLLOUT_CAP:
            frames = [frames[i] for i in rng.choice(len(frames), ROLLOUT_CAP, replace=False)]
        out[kind] = np.stack(frames) if frames else np.zeros((0, 224, 224, 3), np.uint8)
    return Rollouts(out, np.array(last_second_speed_kmh, np.float64))


def stands_in_a_queue(snap) -> bool:
    """Whether the ego stands close behind a standing vehicle in its own lane (QUEUE_* above)."""
    if snap.ego_speed_ms >= QUEUE_STANDING_MS or not len(snap.actor_xy):
        return False
    local = to_ego_frame(np.asarray(snap.actor_xy, np.float64), np.asarray(snap.ego_xy), snap.ego_yaw_rad)
    ahead_m, side_m = local[:, 0], local[:, 1]
    gap_m = ahead_m - snap.ego_extent[0] - np.asarray(snap.actor_extent)[:, 0]
    standing = np.asarray(snap.actor_speed_ms) < QUEUE_STANDING_MS
    in_lane = (ahead_m > 0) & (np.abs(side_m) < QUEUE_LANE_HALF_WIDTH_M)
    return bool(np.any(standing & in_lane & (gap_m < QUEUE_GAP_M)))


def queue_frames(graph, episodes: int, seed: int, progress: bool = True) -> np.ndarray:
    """uint8 (N, 224, 224, 3) frames of the autopilot standing in a queue (`stands_in_a_queue`), every 3rd
    step of `episodes` dense-traffic episodes of up to QUEUE_EPISODE_STEPS steps."""
    from vlmrl.envs.autopilot import Autopilot
    from vlmrl.envs.driving_env import DrivingEnv
    from vlmrl.sim.world import SimWorld

    env = DrivingEnv(SimWorld(graph, seed=seed), traffic="dense", seed=seed)
    pilot, frames = Autopilot(), []
    for episode in tqdm(
        range(episodes), desc=f"queues on {graph.name}", unit="episode", disable=not progress
    ):
        env.reset(seed=seed * 100_000 + QUEUE_EPISODE_OFFSET + episode)
        for step in range(QUEUE_EPISODE_STEPS):
            _, _, terminated, truncated, _ = env.step(pilot(env))
            if terminated or truncated:
                break
            if step % 3 == 0 and stands_in_a_queue(env.snapshot):
                frames.append(env.vlm_frame().copy())
    return np.stack(frames) if frames else np.zeros((0, 224, 224, 3), np.uint8)


def evaluate(
    encoder: Encoder,
    graph,
    goals: list[GoalPair],
    n_frames: int = 600,
    seed: int = 0,
    progress: bool = True,
    rollout_collisions: int = 0,
) -> dict:
    """ROC AUC per goal pair on rendered scenes (danger, collisions only, imminent only vs clear; danger
    vs safe traffic) and, with `rollout_collisions`, on frames of real simulator rollouts (and of the
    autopilot standing in queues)."""
    started = time.perf_counter()
    frames, situations = evaluation_frames(graph, n_frames, seed, progress)
    images = encoder.encode_images(frames)
    scene_sets = {
        "clear": images[situations == Situation.CLEAR],
        "collision": images[np.isin(situations, [int(s) for s in COLLISIONS])],
        "imminent": images[np.isin(situations, [int(s) for s in IMMINENT])],
        "safe_traffic": images[np.isin(situations, [int(s) for s in SAFE_TRAFFIC])],
    }
    walker_frames, walker_situations = pedestrian_frames(graph, n_frames, seed, progress)
    walker_images = encoder.encode_images(walker_frames)
    walker_sets = {"clear": scene_sets["clear"]} | {
        name: walker_images[walker_situations == situation] for situation, name in PEDESTRIAN_SETS.items()
    }
    rollout_sets = {}
    if rollout_collisions:
        rollouts = rollout_frames(graph, rollout_collisions, seed, progress)
        queued = queue_frames(graph, max(1, rollout_collisions // 2), seed, progress)
        rollout_sets = {
            kind: encoder.encode_images(f) if len(f) else None
            for kind, f in (rollouts.frames | {"queued_ahead": queued}).items()
        }
    results = []
    for pair in goals:
        positive, negative = encoder.encode_text([pair.positive, pair.negative])
        row: dict = {"name": pair.name, "positive": pair.positive, "negative": pair.negative}
        row.update(_danger_aucs(scene_sets, positive, negative))
        row["pedestrians"] = pedestrian_aucs(walker_sets, positive, negative)
        if rollout_sets:
            row["rollouts"] = _danger_aucs(rollout_sets, positive, negative)
            row["rollouts"]["last_second_by_ego_speed"] = last_second_by_speed(
                rollout_sets, rollouts.last_second_speed_kmh, positive, negative
            )
            row["rollout_clg_percentiles"] = _clg_percentiles(rollout_sets, positive, negative)
        results.append(row)
    summary = {
        "model": encoder.name,
        "map": graph.name,
        "frames": {kind: len(e) for kind, e in scene_sets.items()},
        "pedestrian_frames": {kind: len(e) for kind, e in walker_sets.items() if kind != "clear"},
        "seed": seed,
        "pairs": results,
    }
    if rollout_sets:
        summary["rollout_frames"] = {k: 0 if e is None else len(e) for k, e in rollout_sets.items()}
    summary["seconds"] = round(time.perf_counter() - started, 1)
    return summary


def _danger_aucs(sets: dict[str, np.ndarray | None], positive: np.ndarray, negative: np.ndarray) -> dict:
    """AUCs of the danger score for danger (collision + imminent), collision and imminent frames against
    clear-road frames, danger against safe and against close traffic, imminent and last-second frames
    against close traffic, and a standing queue ahead against close traffic; a missing set gives None."""
    score = {k: None if e is None or not len(e) else e @ negative - e @ positive for k, e in sets.items()}
    danger = [score[k] for k in ("collision", "imminent") if score[k] is not None]
    score["danger"] = np.concatenate(danger) if danger else None

    def auc(high: str, low: str) -> float | None:
        if score.get(high) is None or score.get(low) is None:
            return None  # a set this source does not have (rendered scenes: no close traffic) or empty
        return separation_auc(score[high], score[low])

    return {
        "auc": auc("danger", "clear"),
        "auc_collision": auc("collision", "clear"),
        "auc_imminent": auc("imminent", "clear"),
        "auc_vs_safe_traffic": auc("danger", "safe_traffic"),
        "auc_vs_close_traffic": auc("danger", "close_traffic"),
        "auc_imminent_vs_close_traffic": auc("imminent", "close_traffic"),
        "auc_last_second_vs_close_traffic": auc("last_second", "close_traffic"),
        "auc_queued_ahead_vs_close_traffic": auc("queued_ahead", "close_traffic"),
    }


def last_second_by_speed(
    sets: dict[str, np.ndarray | None], speed_kmh: np.ndarray, positive: np.ndarray, negative: np.ndarray
) -> list[dict]:
    """Last-second vs close-traffic AUC per band of the ego's speed (LAST_SECOND_SPEED_BANDS_KMH): a frame
    shows 21 m ahead, so a second before a fast crash the other car is often not in it yet. Per band its
    [low, high) km/h (high None for no bound), frame count and AUC (None without frames on either side)."""
    last, close = sets.get("last_second"), sets.get("close_traffic")
    scored = last is not None and close is not None
    last_danger = last @ negative - last @ positive if scored else None
    close_danger = close @ negative - close @ positive if scored else None
    rows = []
    for low, high in LAST_SECOND_SPEED_BANDS_KMH:
        in_band = (speed_kmh >= low) & (speed_kmh < high)
        auc = None
        if scored and in_band.any():
            auc = separation_auc(last_danger[in_band], close_danger)
        rows.append(
            {"speed_kmh": [low, None if math.isinf(high) else high], "frames": int(in_band.sum()), "auc": auc}
        )
    return rows


def pedestrian_aucs(sets: dict[str, np.ndarray], positive: np.ndarray, negative: np.ndarray) -> dict:
    """AUCs of the danger score sim(neg) - sim(pos) for a hit walker against one crossing safely ahead,
    against clear road and against sidewalk walkers, and for a walker about to be hit against one
    crossing and against clear road; `sets` maps pedestrian_hit, pedestrian_imminent, pedestrian_crossing,
    pedestrian_sidewalk and clear to image embeddings (N, D)."""
    score = {kind: e @ negative - e @ positive for kind, e in sets.items()}

    def auc(high: str, low: str) -> float:
        return separation_auc(score[high], score[low])

    return {
        "auc_hit_vs_crossing": auc("pedestrian_hit", "pedestrian_crossing"),
        "auc_hit_vs_clear": auc("pedestrian_hit", "clear"),
        "auc_hit_vs_sidewalk": auc("pedestrian_hit", "pedestrian_sidewalk"),
        "auc_imminent_vs_crossing": auc("pedestrian_imminent", "pedestrian_crossing"),
        "auc_imminent_vs_clear": auc("pedestrian_imminent", "clear"),
    }


def _clg_percentiles(sets: dict[str, np.ndarray | None], positive: np.ndarray, negative: np.ndarray) -> dict:
    """The 5th, 50th and 95th percentiles of the reward's CLG score, 0.5 (sim_pos - sim_neg), per frame
    kind: where a VLM-RL threshold window [theta_min, theta_max] sits for this model."""
    return {
        kind: [round(float(q), 4) for q in np.percentile(0.5 * (e @ positive - e @ negative), [5, 50, 95])]
        for kind, e in sets.items()
        if e is not None and len(e)
    }
