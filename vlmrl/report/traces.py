"""Reward traces like the paper's Figs. 11-13: one evaluation episode rerun step by step.

The episode is the one `vlmrl eval` drove (same map, density, evaluation seed, route and world seed;
the checkpoint eval.json names, else the run's best, else its last; `predict(deterministic=True)` with
one torch thread), or, for a run without eval.json, that episode on the run's map and density with
evaluation seed 0. Every step records the VLM frame and the DrivingState; afterwards the frames are
embedded and the run's own reward method gives, per step, the similarity to each of its prompts, its
raw score (the CLG score for VLM-RL), the normalised score (Eq. 10) where it has one, and the final
reward that training would have labelled. Methods without a VLM get speed and reward only. Beside the
reward, the learner's own expectation (SAC's Q of the action taken, PPO's V) is drawn against the
discounted return the episode then paid: where the two part, the critic did not see what was coming.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vlmrl.core.errors import UserError
from vlmrl.report.runs import Group, Run

DEFAULT_MAX_STEPS = 1500  # a cap for runs without eval.json or an eval without --max-steps (100 s)
STRIP_FRAMES = 6
ROLE_LABELS = {
    "positive": "sim(positive goal)",
    "negative": "sim(negative goal)",
    "target": "sim(target prompt)",
    "baseline": "sim(baseline prompt)",
}


@dataclass
class TraceRequest:
    """Which episode to rerun for a run, and with which checkpoint."""

    group: Group
    run: Run
    map: str
    traffic: str
    eval_seed: int
    route: dict[str, Any]  # index, start, goal, length_m
    max_steps: int | None
    world: str
    model_path: Path
    which: str
    observation: dict[str, Any]  # the episode's lights, walkers and BEV drawing (run_observation's keys)
    record: dict[str, Any] | None = None  # the eval.json record of this episode, when there is one

    @property
    def stem(self) -> str:
        """File name stem of this trace's figure and CSV."""
        return f"{self.group.slug}_seed{self.run.seed}_route{self.route['index']}"


@dataclass
class Trace:
    """One rerun episode's per-step series (steps 1..T) and what it ended with."""

    request: TraceRequest
    dt: float
    speed_kmh: np.ndarray
    reward: np.ndarray
    frames: list[np.ndarray]
    termination: str
    success: bool
    collision_step: int | None
    value: np.ndarray  # the learner's expectation before each step: SAC min-Q(s, a), PPO V(s)
    value_label: str
    gamma: float  # the learner's discount
    similarities: dict[str, np.ndarray] = field(default_factory=dict)  # by prompt role
    score: np.ndarray | None = None
    normalised: np.ndarray | None = None
    target_speed_kmh: np.ndarray | None = None
    thresholds: tuple[float, float] | None = None
    score_label: str = "score"
    method_name: str = ""

    @property
    def return_to_go(self) -> np.ndarray:
        """G_t = r_t + gamma * G_(t+1): what the episode paid from each step on, with the learner's gamma
        (cut at the episode's end, where a time limit leaves the rest to the critic's bootstrap)."""
        out = np.zeros_like(self.reward)
        running = 0.0
        for i in range(len(self.reward) - 1, -1, -1):
            running = float(self.reward[i]) + self.gamma * running
            out[i] = running
        return out

    @property
    def steps(self) -> int:
        """Number of steps recorded."""
        return len(self.reward)

    def matches_eval(self) -> bool | None:
        """Whether the rerun ended as the evaluation's episode did (None without a record)."""
        record = self.request.record
        if record is None:
            return None
        return record.get("steps") == self.steps and record.get("termination") == self.termination


def plan_traces(
    groups: list[Group], per_method: int, routes: list[int] | None, max_steps: int | None
) -> tuple[list[TraceRequest], list[str]]:
    """The episodes to rerun: per group its first run that has a checkpoint, on the first `per_method`
    test routes (or the given route indices); plus notes on groups left without a trace."""
    from vlmrl.eval.protocol import EvalSettings, map_routes, run_observation
    from vlmrl.rl.checkpoints import resolve_checkpoint

    requests: list[TraceRequest] = []
    notes: list[str] = []
    if per_method <= 0:
        return requests, notes
    for group in groups:
        chosen = None
        for run in group.runs:
            try:
                model_path, which = _model_of(run, resolve_checkpoint)
            except UserError as exc:
                notes.append(f"{group.label}, seed {run.seed}: no trace ({exc})")
                continue
            chosen = (run, model_path, which)
            break
        if chosen is None:
            continue
        run, model_path, which = chosen
        settings = (run.evaluation or {}).get("settings", {})
        evaluated_test = run.evaluation is not None and settings.get("routes") == "test"
        map_name = settings["maps"][0] if evaluated_test else run.config.env.map
        traffic = settings["traffic"][0] if evaluated_test else run.config.env.traffic
        eval_seed = int(settings["seeds"][0]) if evaluated_test else 0
        world = settings.get("world", run.config.env.world) if evaluated_test else run.config.env.world
        observation = run_observation(run.config.env)
        if evaluated_test:  # as that evaluation drove (`vlmrl eval` may override lights and walkers)
            observation.update({key: settings[key] for key in observation if key in settings})
        if routes is not None:
            indices = list(routes)
        elif evaluated_test and settings.get("route_indices"):
            indices = list(settings["route_indices"])[:per_method]
        else:
            indices = list(range(per_method))
        check = EvalSettings(maps=(map_name,), traffic=(traffic,), route_indices=tuple(indices), world=world)
        check.check()
        planned = map_routes(check)[map_name]
        steps = max_steps if max_steps is not None else settings.get("max_steps") if evaluated_test else None
        for route in planned:
            record = _record(run, map_name, traffic, eval_seed, route["index"]) if evaluated_test else None
            requests.append(
                TraceRequest(
                    group=group,
                    run=run,
                    map=map_name,
                    traffic=traffic,
                    eval_seed=eval_seed,
                    route=route,
                    max_steps=steps if steps is not None else DEFAULT_MAX_STEPS,
                    world=world,
                    model_path=model_path,
                    which=which,
                    observation=observation,
                    record=record,
                )
            )
    return requests, notes


def _model_of(run: Run, resolve) -> tuple[Path, str]:
    """The checkpoint eval.json names (when the file is still there), else the run's best or last."""
    checkpoint = ((run.evaluation or {}).get("policy") or {}).get("checkpoint") or {}
    path = checkpoint.get("path")
    if path and Path(path).is_file():
        return Path(path), str(checkpoint.get("which", "file"))
    resolved = resolve(run.path)
    return resolved.model_path, resolved.which


def _record(run: Run, map_name: str, traffic: str, seed: int, route_index: int) -> dict[str, Any] | None:
    for record in (run.evaluation or {}).get("records", []):
        if (record.get("map"), record.get("traffic"), record.get("seed")) == (map_name, traffic, seed) and (
            record.get("route_index"),
            record.get("repeat"),
        ) == (route_index, 0):
            return record
    return None


class TraceRunner:
    """Reruns requests one after another, loading each checkpoint, reward method and encoder once."""

    def __init__(self) -> None:
        self._encoders: dict[str, Any] = {}

    def run(self, request: TraceRequest) -> Trace:
        """Re-drive the requested evaluation episode deterministically and record its reward trace."""
        import torch

        from vlmrl.core.state import DrivingState, Termination
        from vlmrl.eval.protocol import episode_seed, eval_env
        from vlmrl.metrics import ROUTE_DEVIATION, ROUTE_DEVIATION_M
        from vlmrl.rewards import reward_method_from_config
        from vlmrl.rl.checkpoints import check_spaces, checkpoint_actor, load_policy_model

        config = request.run.config
        method = reward_method_from_config(config)
        model = load_policy_model(request.model_path, config.algo.name)
        env = eval_env(request.map, request.traffic, request.world, None, **request.observation)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # as the evaluation protocol drives
        try:
            check_spaces(model, env, request.model_path, f"the env on map {request.map!r}")
            route = request.route
            obs, _ = env.reset(
                seed=episode_seed(request.eval_seed, route["index"], 0),
                options={"route": (route["start"], route["goal"])},
            )
            states, frames, values, termination = [], [], [], None
            act = checkpoint_actor(model, config.algo.action_repeat)
            while termination is None:
                action = act(env, obs)
                values.append(learner_value(model, obs, action))
                obs, _, terminated, truncated, info = env.step(action)
                state = info["state"]
                states.append(state)
                frames.append(np.array(env.vlm_frame(), copy=True))
                if terminated or truncated:
                    termination = info["termination"]
                elif abs(float(state.lateral_offset_m)) > ROUTE_DEVIATION_M:
                    termination = ROUTE_DEVIATION
                elif request.max_steps is not None and len(states) >= request.max_steps:
                    termination = Termination.TIME_LIMIT.name.lower()
            dt = float(env.world.dt)
        finally:
            torch.set_num_threads(threads)
            env.close()
        stacked = DrivingState.stack(states)
        collided = np.flatnonzero(np.asarray(stacked.collided, dtype=bool))
        trace = Trace(
            request=request,
            dt=dt,
            speed_kmh=np.asarray(stacked.speed_kmh, dtype=np.float64),
            reward=np.zeros(len(states)),
            frames=frames,
            termination=str(termination),
            success=bool(np.asarray(stacked.success)[-1]),
            collision_step=int(collided[0]) + 1 if len(collided) else None,
            method_name=getattr(method, "paper_name", method.name),
            value=np.asarray(values, dtype=np.float64),
            value_label="Q(s, a), min of the twin critics" if config.algo.name == "sac" else "V(s)",
            gamma=float(model.gamma),
        )
        score = None
        if method.needs_vlm:
            encoder = self._encoder(config)
            texts = method.embed_prompts(encoder)
            embeddings = encoder.encode_images(np.stack(frames))
            from vlmrl.rewards import semantic

            roles = list(method.prompts())
            if roles:
                sims = semantic.similarities(embeddings, [texts[r] for r in roles]).T
                trace.similarities = dict(zip(roles, sims, strict=True))
            score = np.asarray(method.score(embeddings, texts), dtype=np.float64)
            trace.score = score
            trace.score_label = "CLG score" if config.reward.method.startswith("vlm_rl") else "score"
            if hasattr(method, "normalised"):
                trace.normalised = np.asarray(method.normalised(score), dtype=np.float64)
                params = method.params
                trace.thresholds = (float(getattr(params, "theta_min")), float(getattr(params, "theta_max")))  # noqa: B009
                if hasattr(params, "v_max_kmh"):
                    trace.target_speed_kmh = trace.normalised * float(getattr(params, "v_max_kmh"))  # noqa: B009
        trace.reward = np.asarray(method.reward(score, stacked), dtype=np.float64).reshape(-1)
        return trace

    def _encoder(self, config) -> Any:
        from vlmrl.vlm import load_encoder

        name = config.vlm.model
        if name not in self._encoders:
            self._encoders[name] = load_encoder(
                name, device=config.vlm.device, batch_size=config.vlm.batch_size
            )
        return self._encoders[name]


def learner_value(model: Any, obs: Any, action: np.ndarray) -> float:
    """What the learner expects from `obs` on: SAC's min over its twin critics of Q(obs, action), PPO's V(obs)."""
    import torch

    obs_tensor, _ = model.policy.obs_to_tensor(obs)
    with torch.no_grad():
        if hasattr(model, "critic"):
            scaled = model.policy.scale_action(np.asarray(action, dtype=np.float32)[None])
            q = model.critic(obs_tensor, torch.as_tensor(scaled, device=model.device))
            return float(torch.min(torch.cat(q, dim=1)).item())
        return float(model.policy.predict_values(obs_tensor).item())


def marked_steps(trace: Trace, count: int = STRIP_FRAMES) -> list[int]:
    """Evenly spaced steps (1-based) over the episode, plus the collision step, ascending and unique."""
    spaced = np.linspace(1, trace.steps, min(count, trace.steps)).round().astype(int).tolist()
    if trace.collision_step is not None:
        spaced.append(trace.collision_step)
    return sorted(set(spaced))


def write_trace_csv(trace: Trace, path: Path) -> Path:
    """step, time_s, speed_kmh, sim_<role>..., score, normalised, target_speed_kmh, reward, value,
    return_to_go."""
    columns: dict[str, np.ndarray] = {
        "step": np.arange(1, trace.steps + 1),
        "time_s": np.arange(1, trace.steps + 1) * trace.dt,
        "speed_kmh": trace.speed_kmh,
    }
    for role, values in trace.similarities.items():
        columns[f"sim_{role}"] = values
    if trace.score is not None:
        columns["score"] = trace.score
    if trace.normalised is not None:
        columns["normalised_score"] = trace.normalised
    if trace.target_speed_kmh is not None:
        columns["target_speed_kmh"] = trace.target_speed_kmh
    columns["reward"] = trace.reward
    columns["value"] = trace.value
    columns["return_to_go"] = trace.return_to_go
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(list(columns))
        for i in range(trace.steps):
            writer.writerow(
                [str(int(v[i])) if k == "step" else f"{float(v[i]):.6g}" for k, v in columns.items()]
            )
    return path


def plot_trace(trace: Trace, out: Path) -> Path:
    """Frames at the marked steps on top, then the per-step panels, the marked steps as dotted lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    request = trace.request
    steps = np.arange(1, trace.steps + 1)
    # (kind, y label, series): the series a panel draws, as (label, values, style)
    Series = list[tuple[str, np.ndarray, dict[str, Any]]]
    panels: list[tuple[str, str, Series]] = []
    if trace.similarities:
        sims: Series = [(ROLE_LABELS.get(r, f"sim({r})"), v, {}) for r, v in trace.similarities.items()]
        panels.append(("similarity", "cosine similarity", sims))
    if trace.score is not None:
        panels.append(
            ("score", trace.score_label, [(trace.score_label, trace.score, {"color": "tab:purple"})])
        )
    if trace.normalised is not None:
        normalised = [("normalised score (Eq. 10)", trace.normalised, {"color": "tab:green"})]
        panels.append(("normalised", "normalised score", normalised))
    speed: Series = [("ego speed", trace.speed_kmh, {"color": "tab:blue"})]
    if trace.target_speed_kmh is not None:
        target: dict[str, Any] = {"color": "tab:orange", "linestyle": "--", "linewidth": 1.1}
        speed.append(("target speed (normalised score × v_max)", trace.target_speed_kmh, target))
    panels.append(("speed", "speed (km/h)", speed))
    panels.append(
        ("reward", "final reward", [(f"reward ({trace.method_name})", trace.reward, {"color": "black"})])
    )
    value: Series = [
        (f"learner's {trace.value_label}", trace.value, {"color": "tab:brown"}),
        (f"return paid from here (γ = {trace.gamma:g})", trace.return_to_go, {"color": "black"}),
    ]
    panels.append(("value", "return", value))
    marks = marked_steps(trace)
    width, left, right = 12.0, 0.07, 0.77
    frame_in = min((right - left) * width / len(marks), 1.9)  # each frame square, at most 1.9 in
    strip_height, panel_height, top_in, bottom_in = frame_in * 0.95 + 0.4, 1.45, 0.75, 0.55
    height = top_in + strip_height + 0.35 + panel_height * len(panels) + bottom_in
    fig = plt.figure(figsize=(width, height))
    grid = fig.add_gridspec(
        2,
        1,
        height_ratios=[strip_height, panel_height * len(panels)],
        hspace=0.35 / ((strip_height + panel_height * len(panels)) / 2),
        left=left,
        right=right,
        top=1 - top_in / height,
        bottom=bottom_in / height,
    )
    strip = grid[0].subgridspec(1, len(marks), wspace=0.05)
    for column, step in enumerate(marks):
        ax = fig.add_subplot(strip[0, column])
        ax.imshow(trace.frames[step - 1])
        ax.set_anchor("S")  # the frames sit right above the panels, their titles above them
        ax.set_xticks([])
        ax.set_yticks([])
        is_collision = step == trace.collision_step
        title = f"collision, step {step}" if is_collision else f"step {step}"
        ax.set_title(
            f"{title}\n{step * trace.dt:.1f} s", fontsize=8, color="tab:red" if is_collision else "black"
        )
        if is_collision:
            for spine in ax.spines.values():
                spine.set_edgecolor("tab:red")
                spine.set_linewidth(2)
    rows = grid[1].subgridspec(len(panels), 1, hspace=0.08)
    axes: list[Any] = []
    for row, (kind, label, series) in enumerate(panels):
        ax = fig.add_subplot(rows[row, 0], sharex=axes[0] if axes else None)
        axes.append(ax)
        for name, values, style in series:
            ax.plot(steps, values, label=name, **{"linewidth": 1.3, **style})
        if kind == "score" and trace.thresholds is not None:
            for value, name in zip(trace.thresholds, ("θ_min", "θ_max"), strict=True):
                ax.axhline(value, color="0.4", linestyle="--", linewidth=0.8, label=f"{name} = {value:g}")
        elif kind == "normalised":
            ax.set_ylim(-0.05, 1.05)
        elif kind == "reward":
            _keep_terminal_off_scale(ax, trace.reward)
        for step in marks:
            is_collision = step == trace.collision_step
            ax.axvline(
                step,
                color="tab:red" if is_collision else "0.6",
                linestyle="-" if is_collision else ":",
                linewidth=1.2 if is_collision else 0.8,
            )
        ax.set_ylabel(label, fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.005, 1.0), borderaxespad=0, frameon=False)
        if row < len(panels) - 1:
            ax.tick_params(labelbottom=False)
    axes[-1].set_xlabel(f"env step (one step = {trace.dt:.3g} s)", fontsize=9)
    axes[-1].set_xlim(0.5, max(trace.steps, 2) + 0.5)
    ended = f"ended by {trace.termination} after {trace.steps} steps"
    if trace.collision_step is not None:
        ended += f", collision at step {trace.collision_step}"
    fig.suptitle(
        f"{request.group.label} (seed {request.run.seed}, {request.which} checkpoint): test route "
        f"{request.route['index']} on {request.map}, {request.traffic} traffic, eval seed {request.eval_seed}"
        f"\n{ended}",
        fontsize=10,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _keep_terminal_off_scale(ax, reward: np.ndarray) -> None:
    """A terminal penalty far below the other steps (Chen's -200, VLM-RL's -10) would flatten them:
    scale the axis to the other steps and print the last step's value instead."""
    if len(reward) < 3:
        return
    body, last = reward[:-1], float(reward[-1])
    low, high = float(body.min()), float(body.max())
    span = max(high - low, 0.1)
    if low - span <= last <= high + span:
        return
    pad = 0.15 * span
    ax.set_ylim(low - pad, high + pad)
    ax.annotate(
        f"last step: {last:g} (off scale)",
        xy=(len(reward), low - pad if last < low else high + pad),
        xytext=(-6, 8 if last < low else -14),
        textcoords="offset points",
        ha="right",
        fontsize=8,
        color="tab:red",
    )


def describe(trace: Trace) -> str:
    """One line for index.md."""
    matches = trace.matches_eval()
    check = (
        ""
        if matches is None
        else (" (the same end as in eval.json)" if matches else " (eval.json's episode ended differently)")
    )
    reward = trace.reward
    mean = float(np.mean(reward)) if len(reward) else math.nan
    return f"{trace.steps} steps, ended by {trace.termination}{check}; mean reward {mean:.3f}" + (
        f"; collision at step {trace.collision_step}" if trace.collision_step is not None else ""
    )
