"""What a training run reports while it runs: episode metrics, labeller state, progress, checkpoints.

`EpisodeTracker` turns each step's DrivingStates into finished-episode records and keeps the last
`window` of them (the paper's training metrics are over the last 100 episodes). `TrainingCallback`
feeds it from SB3, writes CSV/TensorBoard rows, draws the progress bar, saves checkpoints and stops the
run cleanly when asked (a stop signal, a spent time budget).

SB3 counts a vector step before it calls the callback and stores the step's transition after, so the
callback never sees model and replay buffer agree on the current step. A checkpoint due at step S is
therefore taken at the callback of the step after, where everything stands just after step S; and when
the callback ends training it stores the current transition itself, which SB3 would drop.
"""

from __future__ import annotations

import math
import resource
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, cast

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from vlmrl.metrics import EpisodeAccumulator, EpisodeRecord, manner_shares, summarize, termination_shares
from vlmrl.rl.buffers import STATE_INFO_KEY
from vlmrl.rl.labeller import RewardLabeller

PROGRESS_INTERVAL_S = 0.5


def peak_rss_mb(who: int = resource.RUSAGE_SELF) -> float:
    """Peak resident memory in MB of this process, or with RUSAGE_CHILDREN of its largest child that has
    ended (getrusage gives kB on Linux, bytes on macOS)."""
    return resource.getrusage(who).ru_maxrss / (1024.0 * 1024.0 if sys.platform == "darwin" else 1024.0)


@dataclass(frozen=True)
class TimeBudget:
    """A training time budget: `limit` minutes on the clock `elapsed()` (wall or process CPU minutes of
    training, validation left out); the progress bar counts it when it is the run's limit."""

    limit: float
    unit: str  # how the bar names the minutes: "min" or "CPU min"
    elapsed: Callable[[], float]

    def spent(self) -> bool:
        """Whether the budget is used up."""
        return self.elapsed() >= self.limit


RATE_WINDOW_S = 30.0  # env steps/s shown and logged is over about this much wall time


class EpisodeTracker:
    """Finished episodes of every env, the last `window` of them kept for the metrics, and of those which
    ran a training scenario (env.training_scenario: its env's info at the end holds "scenario")."""

    def __init__(self, n_envs: int, window: int = 100, scenario: bool = False) -> None:
        """`scenario`: the run has a training scenario, so its logs carry scenario_metrics()."""
        self.scenario = scenario
        self.accumulators = [EpisodeAccumulator() for _ in range(n_envs)]
        self.recent: deque[EpisodeRecord] = deque(maxlen=window)
        self.episodes = 0

    def observe(self, infos: list[dict[str, Any]], dones: np.ndarray) -> list[EpisodeRecord]:
        """Feed one vector step's infos; the episodes that finished on it."""
        finished = []
        for accumulator, info, done in zip(self.accumulators, infos, dones, strict=True):
            record = accumulator.step(info[STATE_INFO_KEY], bool(done), info.get("collision_manner"))
            if record is not None:
                finished.append(replace(record, scripted="scenario" in info))
        self.recent.extend(finished)
        self.episodes += len(finished)
        return finished

    def metrics(self) -> dict[str, float]:
        """The paper's training metrics over the last `window` episodes."""
        return summarize(list(self.recent))

    def scenario_metrics(self) -> dict[str, float]:
        """Over the last `window` episodes: the share that ran the training scenario, and their collision
        rate (NaN while none has)."""
        scripted = [r for r in self.recent if r.scripted]
        return {
            "share": len(scripted) / len(self.recent) if self.recent else math.nan,
            "CR": sum(r.collided for r in scripted) / len(scripted) if scripted else math.nan,
        }

    def state_dict(self) -> dict[str, Any]:
        """Counters and recent episodes, for `last/trainer.json` (resume)."""
        return {
            "episodes": self.episodes,
            "recent": [r.to_dict() for r in self.recent],
            "accumulators": [a.state_dict() for a in self.accumulators],
        }

    def load_state_dict(self, saved: dict[str, Any]) -> None:
        """Restore counters and the window (saved before scenarios were tracked: none ran one); episodes cut
        by the checkpoint start afresh."""
        self.episodes = int(saved["episodes"])
        records = [EpisodeRecord(**r) for r in saved["recent"]]
        if "recent_scripted" in saved:  # trainer.json of 2026-12-24/25 kept the flags beside the records
            records = [
                replace(r, scripted=bool(s)) for r, s in zip(records, saved["recent_scripted"], strict=True)
            ]
        self.recent.clear()
        self.recent.extend(records)
        for accumulator, state in zip(self.accumulators, saved["accumulators"], strict=False):
            accumulator.load_state_dict(state)


class TrainingCallback(BaseCallback):
    """Metrics, logs, progress bar, checkpoints and the clean stop of one training run."""

    def __init__(
        self,
        tracker: EpisodeTracker,
        labeller: RewardLabeller,
        total_steps: int,
        log_every: int,
        checkpoint_every: int | None,
        save_checkpoint: Callable[[int, bool], None] | None,
        show_progress: bool = True,
        measure_from: int = 0,
        budgets: tuple[TimeBudget, ...] = (),
        validation_due: Callable[[], bool] | None = None,
        cpu_s: Callable[[], float] = time.process_time,
    ) -> None:
        """`save_checkpoint(step, validate)` writes a checkpoint (every `checkpoint_every` steps, and with
        `validate` whenever `validation_due()` and when a budget ends the run); the first of `budgets` spent
        ends the run, and the first budget (not `total_steps`) is what the progress bar counts; `cpu_s()`
        is the run's CPU seconds (the process's, and a collection worker's) for the per-step rates."""
        super().__init__()
        self.cpu_s = cpu_s
        self.budgets = budgets
        self.validation_due = validation_due
        self.budget_spent = False
        self.measure_from = measure_from
        self.window_start: dict[str, float] | None = None  # counters when the measured window began
        self.lag_sum = 0.0
        self.lag_max = 0.0
        self.lag_samples = 0
        self.tracker = tracker
        self.labeller = labeller
        self.total_steps = total_steps
        self.log_every = log_every
        self.checkpoint_every = checkpoint_every
        self.save_checkpoint = save_checkpoint
        self.show_progress = show_progress
        self.stop_requested = False
        self.bar = None
        self._rates: deque[tuple[float, int]] = deque()
        self._last_draw = 0.0
        self._logged_step: int | None = None  # the env step of the last row written

    def _on_training_start(self) -> None:
        self.start_step = self.num_timesteps
        self.start_time = time.perf_counter()
        self.next_log = (self.num_timesteps // self.log_every + 1) * self.log_every
        if self.checkpoint_every:
            self.next_checkpoint = (self.num_timesteps // self.checkpoint_every + 1) * self.checkpoint_every
        self._rates.append((self.start_time, self.num_timesteps))
        if self.show_progress:
            from tqdm import tqdm

            if self.budgets:  # a time budget ends the run, whatever total_steps says
                budget = self.budgets[0]
                self.bar = tqdm(
                    total=budget.limit,
                    initial=min(budget.elapsed(), budget.limit),
                    unit=budget.unit,
                    bar_format="{l_bar}{bar}| {n:.1f}/{total:g} {unit} [{elapsed}{postfix}]",
                    dynamic_ncols=True,
                    desc="train",
                )
            else:
                self.bar = tqdm(
                    total=self.total_steps,
                    initial=self.num_timesteps,
                    unit="step",
                    dynamic_ncols=True,
                    smoothing=0.05,
                    desc="train",
                )
            self.bar.set_postfix_str("starting")
            self.bar.refresh()

    def _on_step(self) -> bool:
        spent = any(budget.spent() for budget in self.budgets)
        if self.save_checkpoint is not None:
            stored = self.num_timesteps - self.training_env.num_envs  # the step SB3 has stored last
            # a run that validates on a timer also validates the checkpoint its budget ends it with
            timed = self.validation_due is not None and (self.validation_due() or spent)
            if timed or self.checkpoint_due(stored):
                self.checkpoint(stored, validate=timed)
        self.tracker.observe(self.locals["infos"], self.locals["dones"])
        now = time.perf_counter()
        if self.num_timesteps >= self.measure_from:
            if self.window_start is None:
                self.window_start = self.counters()
            lag = self.lag_steps()
            self.lag_sum += lag
            self.lag_max = max(self.lag_max, lag)
            self.lag_samples += 1
        if now - self._rates[-1][0] >= 1.0:
            self._rates.append((now, self.num_timesteps))
            while len(self._rates) > 2 and now - self._rates[0][0] > RATE_WINDOW_S:
                self._rates.popleft()
        if self.num_timesteps >= self.next_log:
            self.next_log += self.log_every
            self.write_log_row()
        if spent:
            self.budget_spent = True
        if self.bar is not None and now - self._last_draw >= PROGRESS_INTERVAL_S:
            self._last_draw = now
            self.draw()
        if self.stop_requested or self.budget_spent:
            self._store_cut_transition()
            return False
        return True

    def checkpoint_due(self, step: int) -> bool:
        """Whether a periodic checkpoint falls due at `step` (the first step at or past the next multiple)."""
        return bool(self.checkpoint_every) and step >= self.next_checkpoint

    def checkpoint(self, step: int, validate: bool) -> None:
        """Save the checkpoint of `step` (this step, or the one before while SB3 has not stored this one):
        the model is saved with `step` as its step count."""
        assert self.save_checkpoint is not None
        if self.checkpoint_due(step):
            assert self.checkpoint_every is not None
            self.next_checkpoint = (step // self.checkpoint_every + 1) * self.checkpoint_every
        counted = self.model.num_timesteps
        self.model.num_timesteps = step
        try:
            self.save_checkpoint(step, validate)
        finally:
            self.model.num_timesteps = counted

    def _store_cut_transition(self) -> None:
        """Store the transition of the step that ends training, as SB3's off-policy loop would have after
        this callback (it returns without it); on-policy (PPO) the unfinished rollout is dropped anyway."""
        replay_buffer = self.locals.get("replay_buffer")
        if replay_buffer is None:
            return
        model = cast(OffPolicyAlgorithm, self.model)
        infos, dones = self.locals["infos"], self.locals["dones"]
        model._update_info_buffer(infos, dones)
        model._store_transition(
            replay_buffer,
            self.locals["buffer_actions"],
            self.locals["new_obs"],
            self.locals["rewards"],
            dones,
            infos,
        )

    def _on_training_end(self) -> None:
        self.write_log_row()
        if self.bar is not None:
            self.draw()
            self.bar.close()

    def counters(self) -> dict[str, float]:
        """Cumulative counters (wall time, env steps, gradient updates, labeller work) for rates over a window."""
        return {
            "time": time.perf_counter(),
            "main_cpu_s": time.thread_time(),  # the callback runs on the training thread
            "process_cpu_s": self.cpu_s(),
            "steps": self.num_timesteps,
            "updates": self.model._n_updates,
            "embedded": self.labeller.embedded,
            "labeller_busy_s": self.labeller.busy_s,
        }

    def window_rates(self) -> dict[str, float]:
        """Rates from the start of the measured window (`measure_from`) to now."""
        if self.window_start is None:
            return {}
        start, end = self.window_start, self.counters()
        wall = max(end["time"] - start["time"], 1e-9)
        busy = end["labeller_busy_s"] - start["labeller_busy_s"]
        steps = max(end["steps"] - start["steps"], 1)
        return {
            "measured_steps": end["steps"] - start["steps"],
            "main_thread_cpu_ms_per_step": 1000.0 * (end["main_cpu_s"] - start["main_cpu_s"]) / steps,
            "process_cpu_ms_per_step": 1000.0 * (end["process_cpu_s"] - start["process_cpu_s"]) / steps,
            "wall_s": wall,
            "env_steps_per_second": (end["steps"] - start["steps"]) / wall,
            "updates_per_second": (end["updates"] - start["updates"]) / wall,
            "labeller_frames_per_second": (end["embedded"] - start["embedded"]) / busy if busy > 0 else 0.0,
            "labeller_busy_fraction": busy / wall,
            "labeller_lag_steps": self.lag_sum / max(self.lag_samples, 1),
            "labeller_lag_steps_max": self.lag_max,
        }

    def env_steps_per_second(self) -> float:
        """Env steps per wall second since the rate window's start."""
        (t0, s0), (t1, s1) = self._rates[0], (time.perf_counter(), self.num_timesteps)
        return (s1 - s0) / (t1 - t0) if t1 > t0 else 0.0

    def lag_steps(self) -> float:
        """Steps per env the labeller is behind the environment."""
        return self.labeller.lag / self.training_env.num_envs

    def draw(self) -> None:
        """Refresh the progress bar: steps, episodes, AS/RC/CR, labeller lag."""
        m = self.tracker.metrics()
        shown = " ".join(
            f"{k} {m[k]:.{d}f}" for k, d in (("AS", 1), ("RC", 2), ("CR", 2)) if not math.isnan(m[k])
        )
        steps = ""
        if self.budgets:
            budget = self.budgets[0]
            self.bar.n = min(budget.elapsed(), budget.limit)
            steps = f"{self.num_timesteps} steps {self.env_steps_per_second():.0f}/s "
        else:
            self.bar.n = min(self.num_timesteps, self.total_steps)
        self.bar.set_postfix_str(
            f"{steps}ep {self.tracker.episodes} {shown} lag {self.lag_steps():.0f}".replace("  ", " ")
        )

    def write_log_row(self) -> None:
        """Record one row of metrics, rates and labeller counters to CSV and TensorBoard, once per env step
        (a run stopped right after a periodic row would otherwise log that step twice)."""
        if self.num_timesteps == self._logged_step:
            return
        self._logged_step = self.num_timesteps
        record = self.logger.record
        for key, value in self.tracker.metrics().items():
            record(f"metrics/{key}", value)
        record("metrics/episodes", self.tracker.episodes)
        recent = list(self.tracker.recent)
        for reason, share in termination_shares(recent).items():
            record(f"ended_by/{reason}", share)
        for manner, share in manner_shares(recent).items():
            record(f"collided_by/{manner}", share)
        if self.tracker.scenario:
            for key, value in self.tracker.scenario_metrics().items():
                record(f"scenario/{key}", value)
        stats = self.labeller.stats()
        elapsed = max(time.perf_counter() - self.start_time, 1e-9)
        record("labeller/lag_steps", self.lag_steps())
        record("labeller/frames_per_second", stats["frames_per_second"])
        record("labeller/busy_fraction", stats["busy_s"] / elapsed)
        record("labeller/env_wait_s", stats["submit_wait_s"])
        record("reward/mean", stats["reward_mean"])
        record("reward/std", stats["reward_std"])
        for key in ("score_mean", "score_std", "score_min", "score_max"):
            if key in stats:
                record(f"semantic/{key}", stats[key])
        record("time/env_steps_per_second", self.env_steps_per_second())
        record("time/elapsed_s", elapsed)
        record("time/total_timesteps", self.num_timesteps)
        self.logger.dump(self.num_timesteps)
