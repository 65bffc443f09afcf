"""One training run: check the config can run, build env/model/labeller, learn, checkpoint, summarise.

Run folder layout:
  config.yaml                 the fully resolved config (profile and its changes included)
  progress.csv, events.*      the metrics (CSV and TensorBoard)
  checkpoints/model_N_steps.zip
  validation.csv              each validation of a checkpoint: step, training minutes (wall, CPU), gradient
                              steps, SR, RC, CR, CS, AS, DS
  best/                       model.zip and validation.json of the best validated checkpoint (BEST_RULE)
  last/                       model.zip, replay_buffer/ (SAC), trainer.json: what --resume continues
Everything that can fail on bad input (unknown method, missing weights, unreachable CARLA, unknown map)
is checked before anything is written.
"""

from __future__ import annotations

import json
import shutil
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vlmrl.config import ExperimentConfig, dump_config, load_config
from vlmrl.core.errors import UserError
from vlmrl.rl.profiles import default_profile, profile_changes

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecEnv

    from vlmrl.rl.algorithms import LabelledPPO, LabelledSAC
    from vlmrl.rl.labeller import RewardLabeller
    from vlmrl.rl.monitor import EpisodeTracker

CONFIG_FILE = "config.yaml"
LAST_DIR = "last"
BEST_DIR = "best"
VALIDATION_FILE = "validation.csv"
VALIDATION_COLUMNS = ("step", "minutes", "cpu_minutes", "gradient_steps", "SR", "RC", "CR", "CS", "AS", "DS")
BEST_RULE = "highest validation SR, then highest RC, then lowest CR; a tie keeps the earlier checkpoint"

# validate(model, checkpoint zip) -> the summary of its episodes on the validation routes (SR, RC, CR, ...)
Validator = Callable[[Any, Path], dict[str, float]]


def validation_key(summary: dict[str, float]) -> tuple[float, float, float]:
    """The order BEST_RULE ranks validated checkpoints by (larger is better)."""
    return (summary["SR"], summary["RC"], -summary["CR"])


@dataclass
class TrainingSummary:
    """What a finished (or interrupted) run did, for the CLI and the benchmark."""

    run_dir: str | None
    steps: int
    start_step: int
    wall_s: float
    env_steps_per_second: float
    gradient_updates: int
    updates_per_second: float
    interrupted: bool
    budget_spent: bool  # stopped by train.budget_minutes / budget_cpu_minutes
    metrics: dict[str, float]
    labeller: dict[str, float] = field(default_factory=dict)
    window: dict[str, float] = field(default_factory=dict)  # rates from `measure_from` to the end


def resolve_config(
    name_or_file: str | None,
    sets: list[str] | None = None,
    profile: str | None = None,
    steps: int | None = None,
    seed: int | None = None,
    n_envs: int | None = None,
) -> ExperimentConfig:
    """File, then the profile's changes, then --set, then the explicit flags; the profile is recorded."""
    sets = list(sets or [])
    flags = [f"train.total_steps={steps}"] if steps is not None else []
    flags += [f"seed={seed}"] if seed is not None else []
    flags += [f"train.n_envs={n_envs}"] if n_envs is not None else []
    as_written = load_config(name_or_file, sets + flags)
    profile = profile or default_profile()
    changes = profile_changes(profile, as_written.algo.name)
    overrides = [f"{key}={json.dumps(value)}" for key, value in changes.items()]
    config = load_config(name_or_file, overrides + sets + flags + [f"profile.name={profile}"])
    dumped = config.model_dump()
    config.profile.changes = {key: value for key, value in changes.items() if _lookup(dumped, key) == value}
    return config


def _lookup(data: dict[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        data = data[part]
    return data


def default_run_dir(config: ExperimentConfig) -> Path:
    """runs/<config name>-<local time>, the folder a run without --run-dir writes to."""
    return Path("runs") / f"{config.name}-{time.strftime('%Y%m%d-%H%M%S')}"


def check_run_dir(run_dir: Path, resume: bool) -> None:
    """UserError unless the folder can be started (new or empty) or resumed (has last/model.zip)."""
    if resume:
        if not (run_dir / LAST_DIR / "model.zip").is_file():
            raise UserError(f"nothing to resume in {run_dir}: it has no {LAST_DIR}/model.zip checkpoint")
    elif run_dir.exists() and any(run_dir.iterdir()):
        raise UserError(
            f"run dir {run_dir} is not empty: pass --resume to continue it or choose another --run-dir"
        )


def load_run_config(run_dir: Path, steps: int | None) -> ExperimentConfig:
    """The saved config of a run (its total steps raised to `steps` if given)."""
    return load_config(
        str(run_dir / CONFIG_FILE), [f"train.total_steps={steps}"] if steps is not None else []
    )


def check_runnable(config: ExperimentConfig):
    """(reward method, encoder or None): everything a run needs from outside, or one UserError."""
    from vlmrl.maps import load_map
    from vlmrl.rewards import reward_method_from_config
    from vlmrl.worlds import check_world

    method = reward_method_from_config(config)
    check_world(config.env.world)
    load_map(config.env.map)
    encoder = None
    if method.needs_vlm:
        from vlmrl.vlm import load_encoder

        encoder = load_encoder(config.vlm.model, device=config.vlm.device, batch_size=config.vlm.batch_size)
    return method, encoder


def resolve_device(name: str) -> str:
    """The torch device for a config's `device` ('auto' picks CUDA when present)."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


class TrainingClock:
    """Minutes of training since the run (or this resumption) started, wall and process CPU, with the
    time spent validating left out, so that budgets and curves count training work only."""

    def __init__(self) -> None:
        self._wall0, self._cpu0 = time.perf_counter(), time.process_time()

    def minutes(self) -> float:
        """Wall-clock training minutes."""
        return (time.perf_counter() - self._wall0) / 60.0

    def cpu_minutes(self) -> float:
        """Process CPU minutes of training (all threads: learner, labeller, env)."""
        return (time.process_time() - self._cpu0) / 60.0

    def exclude(self, wall_s: float, cpu_s: float) -> None:
        """Leave out a span that was not training (a validation)."""
        self._wall0 += wall_s
        self._cpu0 += cpu_s


@dataclass
class _Session:
    """The live parts of one run, built together and closed together."""

    env: VecEnv
    labeller: RewardLabeller
    tracker: EpisodeTracker
    model: LabelledSAC | LabelledPPO
    clock: TrainingClock = field(default_factory=TrainingClock)


class Trainer:
    """Builds and runs one training run; `run()` returns its summary and leaves a resumable checkpoint."""

    def __init__(
        self,
        config: ExperimentConfig,
        run_dir: Path | None,
        *,
        resume: bool = False,
        show_progress: bool = True,
        checkpoints: bool = True,
        measure_from: int = 0,
        validator: Validator | None = None,
    ) -> None:
        """`validator`, when given, scores checkpoints every `train.validate_every` steps; the best is kept."""
        self.config = config
        self.validator = validator if checkpoints and run_dir is not None else None
        self.measure_from = measure_from
        self.run_dir = run_dir
        self.resume = resume
        self.show_progress = show_progress
        self.checkpoints = checkpoints and run_dir is not None
        self.method, self.encoder = check_runnable(config)

    def run(self) -> TrainingSummary:
        """Train to `train.total_steps` (or until Ctrl-C), checkpointing as configured; the run's summary."""
        import torch

        torch.set_num_threads(self.config.train.torch_threads)
        self._write_config()
        session = self._build_session(resolve_device(self.config.train.device))
        callback = self._callback(session)
        start_step, start_updates = session.model.num_timesteps, session.model._n_updates
        try:
            wall, window = self._learn(session, callback)
        finally:
            session.labeller.close()
            session.env.close()
        return self._summary(session, callback, start_step, start_updates, wall, window)

    def _write_config(self) -> None:
        """The resolved config into the run folder (created here, after every check has passed)."""
        if self.run_dir is not None:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            (self.run_dir / CONFIG_FILE).write_text(dump_config(self.config))

    def _build_session(self, device: str) -> _Session:
        """Env, labeller, episode tracker and model: fresh, or restored from `last/` on --resume."""
        from vlmrl.rl.algorithms import LabelledSAC, build_model, load_model
        from vlmrl.rl.envs import make_vec_env
        from vlmrl.rl.labeller import RewardLabeller
        from vlmrl.rl.monitor import EpisodeTracker

        config, train = self.config, self.config.train
        env = make_vec_env(config, train.n_envs, with_frames=self.method.needs_vlm)
        labeller = RewardLabeller(
            self.method,
            self.encoder,
            batch_size=config.vlm.batch_size,
            capacity=train.labeller_queue,
            torch_threads=train.labeller_threads,
        )
        tracker = EpisodeTracker(train.n_envs, train.metrics_window)
        if self.resume:
            last = self._last_dir()
            model = load_model(config, str(last / "model.zip"), env, device)
            tracker.load_state_dict(json.loads((last / "trainer.json").read_text()))
        else:
            model = build_model(config, env, device)
        model.attach_labeller(labeller)
        if self.resume and isinstance(model, LabelledSAC):
            model.replay_buffer.load_from(self._last_dir() / "replay_buffer")
        model.set_logger(self._logger())
        return _Session(env, labeller, tracker, model)

    def _logger(self):
        """SB3 logger writing progress.csv (resumable) and TensorBoard events, or nothing without a run dir."""
        from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat

        from vlmrl.rl.logs import ResumableCsvFormat

        if self.run_dir is None:
            return Logger(None, [])
        csv = ResumableCsvFormat(str(self.run_dir / "progress.csv"))
        return Logger(str(self.run_dir), [csv, TensorBoardOutputFormat(str(self.run_dir))])

    def _callback(self, session: _Session):
        """The training callback: metrics, progress bar, periodic checkpoints and stop requests."""
        from vlmrl.rl.monitor import TrainingCallback

        train = self.config.train

        validate_every = train.validate_every if self.validator is not None else 0
        next_validation = (
            (session.model.num_timesteps // validate_every + 1) * validate_every if validate_every else 0
        )

        every_minutes = train.validate_every_minutes if self.validator is not None else None
        next_minutes = every_minutes

        def save_checkpoint(step: int, validate: bool = False) -> None:
            nonlocal next_validation
            assert self.run_dir is not None
            (self.run_dir / "checkpoints").mkdir(exist_ok=True)
            path = self.run_dir / "checkpoints" / f"model_{step}_steps.zip"
            session.model.save(path)
            if validate_every and step >= next_validation:
                next_validation = (step // validate_every + 1) * validate_every
                validate = True
            if validate:
                self._validate(session, step, path)
            self._save_last(session)

        def on_step(step: int) -> bool:
            nonlocal next_minutes
            if every_minutes and next_minutes is not None and session.clock.minutes() >= next_minutes:
                next_minutes = (session.clock.minutes() // every_minutes + 1) * every_minutes
                save_checkpoint(step, validate=True)
            spent_wall = train.budget_minutes is not None and session.clock.minutes() >= train.budget_minutes
            spent_cpu = (
                train.budget_cpu_minutes is not None
                and session.clock.cpu_minutes() >= train.budget_cpu_minutes
            )
            return spent_wall or spent_cpu

        timed = every_minutes is not None or train.budget_minutes or train.budget_cpu_minutes

        return TrainingCallback(
            session.tracker,
            session.labeller,
            total_steps=train.total_steps,
            log_every=train.log_every,
            checkpoint_every=train.checkpoint_every if self.checkpoints else None,
            save_checkpoint=save_checkpoint if self.checkpoints else None,
            show_progress=self.show_progress,
            measure_from=self.measure_from,
            step_hook=on_step if timed else None,
        )

    def _learn(self, session: _Session, callback) -> tuple[float, dict[str, float]]:
        """SB3's learn() with Ctrl-C turned into a clean stop; (wall seconds, steady-state rates)."""
        model = session.model
        previous_handler = signal.getsignal(signal.SIGINT)

        def request_stop(signum: int, frame: Any) -> None:
            callback.stop_requested = True
            signal.signal(signal.SIGINT, signal.default_int_handler)  # a second Ctrl-C interrupts at once

        signal.signal(signal.SIGINT, request_stop)
        started = time.perf_counter()
        try:
            model.learn(
                total_timesteps=max(self.config.train.total_steps - model.num_timesteps, 0),
                callback=callback,
                log_interval=None,
                reset_num_timesteps=not self.resume,
            )
            session.labeller.flush()
            wall = time.perf_counter() - started
            window = callback.window_rates()
            if self.checkpoints:
                self._save_last(session)
        finally:
            signal.signal(signal.SIGINT, previous_handler)
        return wall, window

    def _summary(
        self,
        session: _Session,
        callback,
        start_step: int,
        start_updates: int,
        wall: float,
        window: dict[str, float],
    ) -> TrainingSummary:
        """What the run did: steps, rates, the last episodes' metrics, the labeller's counters."""
        model = session.model
        steps = model.num_timesteps - start_step
        updates = model._n_updates - start_updates
        return TrainingSummary(
            run_dir=str(self.run_dir) if self.run_dir is not None else None,
            steps=model.num_timesteps,
            start_step=start_step,
            wall_s=wall,
            env_steps_per_second=steps / wall if wall > 0 else 0.0,
            gradient_updates=updates,
            updates_per_second=updates / wall if wall > 0 else 0.0,
            interrupted=callback.stop_requested,
            budget_spent=callback.budget_spent,
            metrics=session.tracker.metrics(),
            labeller=session.labeller.stats(),
            window=window,
        )

    def _validate(self, session: _Session, step: int, checkpoint: Path) -> None:
        """Score one checkpoint on the validation routes, log it, and keep it as best/ if it ranks first."""
        assert self.validator is not None and self.run_dir is not None
        minutes, cpu_minutes = session.clock.minutes(), session.clock.cpu_minutes()
        wall0, cpu0 = time.perf_counter(), time.process_time()
        summary = self.validator(session.model, checkpoint)
        session.clock.exclude(time.perf_counter() - wall0, time.process_time() - cpu0)
        counts = {"minutes": minutes, "cpu_minutes": cpu_minutes, "gradient_steps": session.model._n_updates}
        log = self.run_dir / VALIDATION_FILE
        row = [str(step), *(f"{(counts | summary)[k]:.6g}" for k in VALIDATION_COLUMNS[1:])]
        with log.open("a") as out:
            if out.tell() == 0:
                out.write(",".join(VALIDATION_COLUMNS) + "\n")
            out.write(",".join(row) + "\n")
        best = self.run_dir / BEST_DIR
        record = best / "validation.json"
        if record.is_file() and validation_key(summary) <= validation_key(
            json.loads(record.read_text())["summary"]
        ):
            return
        staging = best.with_name(f"{BEST_DIR}.tmp")
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        shutil.copyfile(checkpoint, staging / "model.zip")
        document = {
            "step": step,
            "checkpoint": checkpoint.name,
            "rule": BEST_RULE,
            "summary": summary,
        } | counts
        (staging / "validation.json").write_text(json.dumps(document, indent=2, allow_nan=True))
        shutil.rmtree(best, ignore_errors=True)
        staging.rename(best)

    def _last_dir(self) -> Path:
        assert self.run_dir is not None
        return self.run_dir / LAST_DIR

    def _save_last(self, session: _Session) -> None:
        """Model, replay buffer (SAC) and tracker state, swapped in atomically as `last/`."""
        from vlmrl.rl.algorithms import LabelledSAC

        model, tracker = session.model, session.tracker
        session.labeller.flush()
        last = self._last_dir()
        staging = last.with_name(f"{LAST_DIR}.tmp")
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        model.save(staging / "model.zip")
        if isinstance(model, LabelledSAC):
            model.replay_buffer.save_to(staging / "replay_buffer")
        (staging / "trainer.json").write_text(json.dumps(tracker.state_dict()))
        shutil.rmtree(last, ignore_errors=True)
        staging.rename(last)
