"""One training run: check the config can run, build env/model/labeller, learn, checkpoint, summarise.

Run folder layout:
  config.yaml                 the fully resolved config (profile and its changes included)
  progress.csv, events.*      the metrics (CSV and TensorBoard)
  checkpoints/model_N_steps.zip
  validation.csv              each validation of a checkpoint: step, training minutes (wall, CPU), gradient
                              steps, validation episodes, SR, RC, CR, CS, AS, DS
  best/                       model.zip and validation.json of the best validated checkpoint (BEST_RULE)
  last/                       model.zip, replay_buffer/ (SAC), trainer.json (episode tracker, training
                              minutes): what --resume continues
Everything that can fail on bad input (unknown method, missing weights, unreachable CARLA, unknown map,
a damaged checkpoint to resume) is checked before anything is written, and a fresh start that fails
before its first checkpoint removes what it created. SIGINT and SIGTERM stop the run with a checkpoint
(a second one stops it at once). Checkpoints are written beside their target and swapped in whole, so a
crash while one is written leaves the previous one (docs/reliability.md).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vlmrl.config import ExperimentConfig, TrainConfig, dump_config, load_config
from vlmrl.core.errors import UserError, WorldConnectionLost
from vlmrl.core.files import check_output_dir
from vlmrl.rl.checkpoints import (
    BEST_DIR,
    CHECKPOINTS_DIR,
    CONFIG_FILE,
    LAST_DIR,
    MODEL_FILE,
    REPLAY_DIR,
    TRAINER_FILE,
    ResumePoint,
    check_resume,
    last_model,
    replace_folder,
    trainer_document,
)
from vlmrl.rl.profiles import default_profile, profile_changes

if TYPE_CHECKING:
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import VecEnv

    from vlmrl.rl.algorithms import LabelledPPO, LabelledSAC
    from vlmrl.rl.labeller import RewardLabeller
    from vlmrl.rl.monitor import EpisodeTracker, TimeBudget, TrainingCallback

__all__ = [
    "BEST_DIR",
    "CONFIG_FILE",
    "LAST_DIR",
    "Trainer",
    "TrainingClock",
    "UNTIL_BUDGET_STEPS",
    "check_run_dir",
    "resolve_config",
]

VALIDATION_FILE = "validation.csv"
VALIDATION_COLUMNS = (
    *("step", "minutes", "cpu_minutes", "gradient_steps", "episodes"),
    *("SR", "RC", "CR", "CS", "AS", "DS"),
)
BEST_RULE = "highest validation SR, then highest RC, then lowest CR; a tie keeps the earlier checkpoint"
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
# The step count of a run that a time budget ends: out of reach, so the learning-rate schedule (over
# total_steps) stays at its start, as in every budgeted run measured in docs/results.
UNTIL_BUDGET_STEPS = 100_000_000
STAGED_MODEL = "model_{step}_steps.zip.tmp"  # a periodic checkpoint while it is written (hidden: a dot first)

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
    interrupted: bool  # stopped by SIGINT or SIGTERM (`stop_signal`)
    budget_spent: bool  # stopped by train.budget_minutes / budget_cpu_minutes
    metrics: dict[str, float]
    labeller: dict[str, float] = field(default_factory=dict)
    window: dict[str, float] = field(default_factory=dict)  # rates from `measure_from` to the end
    stop_signal: int | None = None  # the signal number that stopped it
    worker_peak_rss_mb: float | None = None  # a collection worker's peak memory (`train.collect_in_worker`)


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
    changes = profile_changes(profile, as_written.algo.name, as_written.env.world)
    overrides = [f"{key}={json.dumps(value)}" for key, value in changes.items()]
    config = load_config(name_or_file, overrides + sets + flags + [f"profile.name={profile}"])
    dumped = config.model_dump()
    config.profile.changes = {key: value for key, value in changes.items() if _lookup(dumped, key) == value}
    if config.algo.sac.bev_shift_px and not config.algo.sac.shared_encoder:
        raise UserError(
            "algo.sac.bev_shift_px needs algo.sac.shared_encoder: true (the shift is that learner's; the cpu "
            "profile sets it): set it too, or leave the shift at 0"
        )
    return config


def _lookup(data: dict[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        data = data[part]
    return data


def default_run_dir(config: ExperimentConfig) -> Path:
    """runs/<config name>-<local time>, the folder a run without --run-dir writes to."""
    return Path("runs") / f"{config.name}-{time.strftime('%Y%m%d-%H%M%S')}"


def check_run_dir(run_dir: Path, resume: bool = False) -> None:
    """UserError unless the folder can be started (new or empty) or, with `resume`, resumed (every file
    of its last/ checkpoint whole: `check_resume`)."""
    if resume:
        check_resume(run_dir)
        return
    check_output_dir(run_dir, "--run-dir")  # also the default runs/... folder nobody named
    if not run_dir.exists() or not any(run_dir.iterdir()):
        return
    if (run_dir / CONFIG_FILE).is_file() and last_model(run_dir) is None:
        raise UserError(
            f"run dir {run_dir} holds a start that was killed before its first checkpoint (a {CONFIG_FILE}, "
            f"no {LAST_DIR}/{MODEL_FILE}): nothing in it can be resumed; delete it or choose another --run-dir"
        )
    raise UserError(
        f"run dir {run_dir} is not empty: pass --resume to continue it or choose another --run-dir"
    )


def check_runnable(config: ExperimentConfig):
    """(reward method, encoder or None): everything a run needs from outside, or one UserError."""
    from vlmrl.maps import load_map
    from vlmrl.rewards import reward_method_from_config
    from vlmrl.worlds import check_world

    method = reward_method_from_config(config)
    check_world(
        config.env.world, config.carla, config.train.n_envs, validation=config.train.validate_every > 0
    )
    graph = load_map(config.env.map)
    if config.env.training_scenario is not None:
        from vlmrl.scenarios.registry import get_scenario

        get_scenario(config.env.training_scenario).spots(graph)  # UserError: unknown, or the map has no spot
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


CPU_MINUTES = "CPU min"


def time_budgets(train: TrainConfig, clock: TrainingClock) -> tuple[TimeBudget, ...]:
    """The run's time budgets on its training clock: wall-clock minutes first, then CPU minutes."""
    from vlmrl.rl.monitor import TimeBudget

    budgets = []
    if train.budget_minutes is not None:
        budgets.append(TimeBudget(train.budget_minutes, "min", clock.minutes))
    if train.budget_cpu_minutes is not None:
        budgets.append(TimeBudget(train.budget_cpu_minutes, CPU_MINUTES, clock.cpu_minutes))
    return tuple(budgets)


def validation_clock(budgets: tuple[TimeBudget, ...], clock: TrainingClock) -> Callable[[], float]:
    """The minutes `train.validate_every_minutes` counts: CPU minutes under a CPU-time budget alone (so a
    loaded machine validates as often per unit of training as a quiet one), else wall-clock minutes."""
    return clock.cpu_minutes if [b.unit for b in budgets] == [CPU_MINUTES] else clock.minutes


class TrainingClock:
    """Minutes of training, wall and process CPU, counted on from the minutes a resumed run had spent, with
    the time spent validating left out, so that budgets and curves count training work only, across
    resumes."""

    def __init__(
        self, minutes: float = 0.0, cpu_minutes: float = 0.0, worker_cpu_s: Callable[[], float] | None = None
    ) -> None:
        self._worker_cpu_s = worker_cpu_s
        self._wall0 = time.perf_counter() - 60.0 * minutes
        self._cpu0 = self.cpu_s() - 60.0 * cpu_minutes

    def cpu_s(self) -> float:
        """CPU seconds this process has used (all threads), plus its env subprocesses' or collection
        worker's."""
        return time.process_time() + (self._worker_cpu_s() if self._worker_cpu_s is not None else 0.0)

    def minutes(self) -> float:
        """Wall-clock training minutes."""
        return (time.perf_counter() - self._wall0) / 60.0

    def cpu_minutes(self) -> float:
        """CPU minutes of training (learner, labeller, envs, and their subprocesses or collection worker)."""
        return (self.cpu_s() - self._cpu0) / 60.0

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
    clock: TrainingClock


class Trainer:
    """Builds and runs one training run; `run()` returns its summary and leaves a resumable checkpoint."""

    def __init__(
        self,
        config: ExperimentConfig,
        run_dir: Path | None,
        *,
        resume: ResumePoint | None = None,
        show_progress: bool = True,
        checkpoints: bool = True,
        measure_from: int = 0,
        validator: Validator | None = None,
    ) -> None:
        """`resume` (from `check_resume`) continues the run in `run_dir`; `validator`, when given, scores
        checkpoints every `train.validate_every` steps and the best is kept."""
        self.config = config
        self.validator = validator if checkpoints and run_dir is not None else None
        self.measure_from = measure_from
        self.run_dir = run_dir
        self.resume = resume
        self.show_progress = show_progress
        self.checkpoints = checkpoints and run_dir is not None
        self.stop_signal: int | None = None  # the SIGINT or SIGTERM that asked the run to stop
        self._callback: TrainingCallback | None = None
        self._fresh_dir: tuple[Path | None, frozenset[Path]] | None = None  # what a fresh start found
        self.method, self.encoder = check_runnable(config)

    def run(self, on_ready: Callable[[], None] | None = None) -> TrainingSummary:
        """Train to `train.total_steps` (or a time budget, SIGINT or SIGTERM), checkpointing as configured;
        the run's summary. Nothing is written before the session is built (on --resume: loaded), which is
        when `on_ready()` is called."""
        import torch

        torch.set_num_threads(self.config.train.torch_threads)
        with self._stop_signals():
            session = self._build_session(resolve_device(self.config.train.device))
            if on_ready is not None:
                on_ready()
            logger = None
            try:
                self._prepare_run_dir()
                logger = self._logger()
                session.model.set_logger(logger)
                callback = self._callback = self._make_callback(session)
                start_step, start_updates = session.model.num_timesteps, session.model._n_updates
                wall, window = self._learn(session, callback)
            except BaseException:
                self._remove_failed_start()
                raise
            finally:
                session.labeller.close()
                session.env.close()
                if logger is not None:
                    logger.close()
        return self._summary(session, callback, start_step, start_updates, wall, window)

    @contextmanager
    def _stop_signals(self) -> Iterator[None]:
        """While the run goes on, SIGINT and SIGTERM ask it to stop with a checkpoint; a second one stops
        it at once (KeyboardInterrupt). The previous handlers are restored after."""

        def request_stop(signum: int, frame: Any) -> None:
            if self.stop_signal is not None:
                raise KeyboardInterrupt
            self.stop_signal = signum
            if self._callback is not None:
                self._callback.stop_requested = True

        previous = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}
        for signum in STOP_SIGNALS:
            signal.signal(signum, request_stop)
        try:
            yield
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)

    def _prepare_run_dir(self) -> None:
        """A fresh start creates the folder and writes config.yaml, noting what it created; a resumed run
        drops the log rows written past its checkpoint and rewrites config.yaml only if --steps (or
        `profiles.refit_to_this_machine`) changed it."""
        if self.run_dir is None:
            return
        if self.resume is None:
            created = self.run_dir
            while not created.parent.exists():
                created = created.parent
            found = frozenset(self.run_dir.iterdir()) if self.run_dir.is_dir() else frozenset()
            self._fresh_dir = (None if self.run_dir.exists() else created, found)
            self.run_dir.mkdir(parents=True, exist_ok=True)
        else:
            from vlmrl.rl.logs import STEP_COLUMN, trim_csv

            trim_csv(self.run_dir / "progress.csv", STEP_COLUMN, self.resume.steps)
            trim_csv(self.run_dir / VALIDATION_FILE, "step", self.resume.steps)
            for half_written in (self._last_dir().with_name(f"{LAST_DIR}.tmp"), *self._staged_models()):
                _remove(half_written)
        path, text = self.run_dir / CONFIG_FILE, dump_config(self.config)
        if not path.is_file() or path.read_text() != text:
            staging = path.with_name(f".{CONFIG_FILE}.{os.getpid()}.tmp")
            staging.write_text(text)
            os.replace(staging, path)

    def _staged_models(self) -> list[Path]:
        """Periodic checkpoints a crash left half-written (`.model_N_steps.zip.tmp`)."""
        assert self.run_dir is not None
        return sorted((self.run_dir / CHECKPOINTS_DIR).glob(f".{STAGED_MODEL.format(step='*')}"))

    def _remove_failed_start(self) -> None:
        """After a fresh start failed before its first checkpoint: remove what it created, nothing else."""
        if self._fresh_dir is None or self.run_dir is None or last_model(self.run_dir) is not None:
            return
        created, found = self._fresh_dir
        if created is not None:
            _remove(created)
            return
        for entry in self.run_dir.iterdir():
            if entry not in found:
                _remove(entry)

    def _build_session(self, device: str) -> _Session:
        """Env, labeller, episode tracker, clock and model: fresh, or restored from `last/` on --resume;
        reads only."""
        from vlmrl.rl.algorithms import LabelledSAC, build_model, load_model
        from vlmrl.rl.collector import WorkerVecEnv
        from vlmrl.rl.envs import CpuCountedSubprocVecEnv, make_vec_env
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
        tracker = EpisodeTracker(
            train.n_envs, train.metrics_window, scenario=config.env.training_scenario is not None
        )
        worker_cpu_s = env.worker_cpu_s if isinstance(env, WorkerVecEnv | CpuCountedSubprocVecEnv) else None
        if self.resume is None:
            model = build_model(config, env, device)
            clock = TrainingClock(worker_cpu_s=worker_cpu_s)
        else:
            last = self._last_dir()
            try:
                model = load_model(config, str(last / MODEL_FILE), env, device)
                tracker.load_state_dict(self.resume.tracker)
            except (
                Exception
            ) as exc:  # SB3 raises anything from zip, pickle, torch or the policy's constructor
                reason = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                raise UserError(
                    f"cannot resume {self.run_dir}: its {LAST_DIR}/{MODEL_FILE} or {TRAINER_FILE} does not "
                    f"load ({type(exc).__name__}: {reason}); start afresh with another --run-dir"
                ) from None
            clock = TrainingClock(self.resume.minutes, self.resume.cpu_minutes, worker_cpu_s)
        model.attach_labeller(labeller)
        if self.resume is not None and isinstance(model, LabelledSAC):
            model.replay_buffer.load_from(self._last_dir() / REPLAY_DIR)
        return _Session(env, labeller, tracker, model, clock)

    def _logger(self) -> Logger:
        """SB3 logger writing progress.csv (resumable) and TensorBoard events, or nothing without a run dir."""
        from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat

        from vlmrl.rl.logs import ResumableCsvFormat

        if self.run_dir is None:
            return Logger(None, [])
        csv = ResumableCsvFormat(str(self.run_dir / "progress.csv"))
        return Logger(str(self.run_dir), [csv, TensorBoardOutputFormat(str(self.run_dir))])

    def _make_callback(self, session: _Session) -> TrainingCallback:
        """The training callback: metrics, progress bar, periodic (and timed) checkpoints, budgets, stops."""
        from vlmrl.rl.monitor import TrainingCallback

        train, clock = self.config.train, session.clock

        validate_every = train.validate_every if self.validator is not None else 0
        next_validation = (
            (session.model.num_timesteps // validate_every + 1) * validate_every if validate_every else 0
        )
        budgets = time_budgets(train, clock)
        cadence = validation_clock(budgets, clock)
        every_minutes = train.validate_every_minutes if self.validator is not None else None
        next_minutes = (cadence() // every_minutes + 1) * every_minutes if every_minutes else 0.0

        def save_checkpoint(step: int, validate: bool) -> None:
            nonlocal next_validation
            assert self.run_dir is not None
            (self.run_dir / CHECKPOINTS_DIR).mkdir(exist_ok=True)
            path = self.run_dir / CHECKPOINTS_DIR / f"model_{step}_steps.zip"
            staging = path.with_name(f".{STAGED_MODEL.format(step=step)}")
            session.model.save(staging)
            os.replace(staging, path)
            if validate_every and step >= next_validation:
                next_validation = (step // validate_every + 1) * validate_every
                validate = True
            if validate and self.stop_signal is None:  # a stop signal leaves no time to validate
                self._validate(session, step, path)
            self._save_last(session)

        def validation_due() -> bool:
            nonlocal next_minutes
            if cadence() < next_minutes:
                return False
            next_minutes = (cadence() // every_minutes + 1) * every_minutes
            return True

        callback = TrainingCallback(
            session.tracker,
            session.labeller,
            total_steps=train.total_steps,
            log_every=train.log_every,
            checkpoint_every=train.checkpoint_every if self.checkpoints else None,
            save_checkpoint=save_checkpoint if self.checkpoints else None,
            show_progress=self.show_progress,
            measure_from=self.measure_from,
            budgets=budgets,
            validation_due=validation_due if every_minutes else None,
            cpu_s=clock.cpu_s,
        )
        callback.stop_requested = self.stop_signal is not None
        return callback

    def _learn(self, session: _Session, callback: TrainingCallback) -> tuple[float, dict[str, float]]:
        """SB3's learn() to the run's total steps, a time budget or a stop signal, then the last checkpoint
        (the periodic one too when it falls due on the last step); (wall seconds, steady-state rates).
        A world that lost its server (WorldConnectionLost) is checkpointed too, then re-raised."""
        model = session.model
        started = time.perf_counter()
        try:
            model.learn(
                total_timesteps=max(self.config.train.total_steps - model.num_timesteps, 0),
                callback=callback,
                log_interval=None,
                reset_num_timesteps=self.resume is None,
            )
        except WorldConnectionLost:
            if self.checkpoints:  # SB3 never counted the step whose env.step raised: all else agrees
                self._save_last(session)
            raise
        session.labeller.flush()
        wall = time.perf_counter() - started
        window = callback.window_rates()
        if self.checkpoints:
            if callback.checkpoint_due(model.num_timesteps):
                callback.checkpoint(model.num_timesteps, validate=False)
            else:
                self._save_last(session)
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
        from vlmrl.rl.collector import WorkerVecEnv

        model, env = session.model, session.env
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
            stop_signal=self.stop_signal,
            budget_spent=callback.budget_spent,
            metrics=session.tracker.metrics(),
            labeller=session.labeller.stats(),
            window=window,
            worker_peak_rss_mb=env.worker_peak_rss_mb() if isinstance(env, WorkerVecEnv) else None,
        )

    def _validate(self, session: _Session, step: int, checkpoint: Path) -> None:
        """Score one checkpoint on the validation routes, log it, and keep it as best/ if it ranks first."""
        assert self.validator is not None and self.run_dir is not None
        minutes, cpu_minutes = session.clock.minutes(), session.clock.cpu_minutes()
        wall0, cpu0 = time.perf_counter(), session.clock.cpu_s()
        summary = self.validator(session.model, checkpoint)
        session.clock.exclude(time.perf_counter() - wall0, session.clock.cpu_s() - cpu0)
        counts = {"minutes": minutes, "cpu_minutes": cpu_minutes, "gradient_steps": session.model._n_updates}
        from vlmrl.rl.logs import ResumableCsvFormat

        # a run from before a column existed gains it, its earlier rows left empty there
        log = ResumableCsvFormat(str(self.run_dir / VALIDATION_FILE))
        values = counts | summary
        log.write({"step": step} | {k: _six_digits(values[k]) for k in VALIDATION_COLUMNS[1:]}, {})
        log.close()
        best = self.run_dir / BEST_DIR
        record = best / "validation.json"
        if record.is_file() and validation_key(summary) <= validation_key(
            json.loads(record.read_text())["summary"]
        ):
            return
        staging = best.with_name(f"{BEST_DIR}.tmp")
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        shutil.copyfile(checkpoint, staging / MODEL_FILE)
        document = {
            "step": step,
            "checkpoint": checkpoint.name,
            "rule": BEST_RULE,
            "summary": summary,
        } | counts
        (staging / "validation.json").write_text(json.dumps(document, indent=2, allow_nan=True))
        replace_folder(staging, best)

    def _last_dir(self) -> Path:
        assert self.run_dir is not None
        return self.run_dir / LAST_DIR

    def _save_last(self, session: _Session) -> None:
        """Model, replay buffer (SAC), tracker state and training minutes, swapped in whole as `last/`."""
        from vlmrl.rl.algorithms import LabelledSAC

        model, tracker, clock = session.model, session.tracker, session.clock
        session.labeller.flush()
        last = self._last_dir()
        staging = last.with_name(f"{LAST_DIR}.tmp")
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        model.save(staging / MODEL_FILE)
        if isinstance(model, LabelledSAC):
            model.replay_buffer.save_to(staging / REPLAY_DIR)
        document = trainer_document(tracker.state_dict(), clock.minutes(), clock.cpu_minutes())
        (staging / TRAINER_FILE).write_text(json.dumps(document))
        replace_folder(staging, last)


def _six_digits(value: float) -> float:
    """A count as it is, a measure to 6 significant digits (the validation log's cells)."""
    return value if isinstance(value, int) else float(f"{value:.6g}")


def _remove(path: Path) -> None:
    """Delete a file or a folder tree, if it is there."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()
