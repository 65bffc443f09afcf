"""What a run's files say: where they lie in the suite folder, its record of attempts, and its state.

A run's state is read from its folder and its record, never from suite.json:
  pending      no `last/model.zip` (a folder left without one is cleared before training afresh)
  interrupted  a checkpoint short of the budget: `vlmrl train --resume`
  trained      a checkpoint at the budget (its steps, or the training minutes its trainer.json records
               against the config's time budget, which the trainer counts across resumes), no eval.json
  done         eval/eval.json: skipped
"""

from __future__ import annotations

import json
import os
import socket
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlmrl.config import load_config
from vlmrl.core.errors import UserError
from vlmrl.experiment.plan import LOGS_DIR, Budget, RunSpec
from vlmrl.rl.checkpoints import CONFIG_FILE, last_model, limit_reached, model_steps, saved_minutes

EVAL_SUMMARY_KEYS = ("episodes", "SR", "RC", "CR", "CS", "AS", "TD", "DS")


@dataclass
class RunPaths:
    """The files of one run: its `vlmrl train` folder under the suite folder and its files in logs/."""

    out: Path
    name: str

    @property
    def run_dir(self) -> Path:
        """The run's `vlmrl train` folder."""
        return self.out / self.name

    @property
    def config(self) -> Path:
        """The config the trainer saved (and a resumed attempt reads)."""
        return self.run_dir / CONFIG_FILE

    @property
    def eval_dir(self) -> Path:
        """Where `vlmrl eval` of the run writes."""
        return self.run_dir / "eval"

    @property
    def eval_json(self) -> Path:
        """The test result; its presence means the run is done."""
        return self.eval_dir / "eval.json"

    def log(self, kind: str) -> Path:
        """logs/<run>.<kind>.log: the output of its `train` or `eval` subprocesses, appended."""
        return self.out / LOGS_DIR / f"{self.name}.{kind}.log"

    @property
    def record(self) -> Path:
        """logs/<run>.json: its `RunRecord`."""
        return self.out / LOGS_DIR / f"{self.name}.json"

    @property
    def pid(self) -> Path:
        """logs/<run>.pid: the child process working on the run, while one does."""
        return self.out / LOGS_DIR / f"{self.name}.pid"


@dataclass
class RunRecord:
    """logs/<run>.json: the attempts on one run (written only by whoever executes the run)."""

    attempts: list[dict[str, Any]] = field(default_factory=list)
    error: str | None = None  # why the last attempt failed (None once one succeeds)

    @classmethod
    def load(cls, path: Path) -> RunRecord:
        """The record at `path`; an empty one when it is missing or unreadable."""
        try:
            data = json.loads(path.read_text())
            return cls(list(data["attempts"]), data.get("error"))
        except (OSError, ValueError, KeyError, TypeError):
            return cls()

    def save(self, path: Path) -> None:
        """Replace the record at `path` atomically."""
        write_json(path, {"attempts": self.attempts, "error": self.error})


def write_json(path: Path, data: Any) -> None:
    """Replace `path` atomically with `data` as indented JSON (its folder created if need be)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    staging.write_text(json.dumps(data, indent=1, allow_nan=True) + "\n")
    os.replace(staging, path)


def saved_steps(model_zip: Path) -> int | None:
    """`num_timesteps` of an SB3 checkpoint; None while it is unreadable (being written, or damaged)."""
    try:
        return model_steps(model_zip)
    except UserError:
        return None


def _limit_reached(paths: RunPaths, steps: int, budget: Budget) -> bool:
    """Whether the run's checkpoint at `steps` reached the budget: the suite's steps, or the limits of the
    run's saved config against the training minutes its trainer.json records."""
    minutes = saved_minutes(paths.run_dir)
    overrides = [f"train.total_steps={budget.steps}"] if budget.steps is not None else []
    try:
        config = load_config(str(paths.config), overrides)
    except UserError:
        return False  # a resumed attempt fails on it, and its record says why
    return limit_reached(config, steps, *(minutes or (0.0, 0.0))) is not None


@dataclass(frozen=True)
class RunStatus:
    """What a run's files say: pending (train afresh), interrupted (resume), trained (evaluate), done."""

    state: str
    steps: int | None = None
    minutes: float | None = None  # training minutes (wall) at its checkpoint, as its trainer counted them
    error: str | None = None
    busy_pid: int | None = None
    summary: dict[str, Any] | None = None

    def describe(self) -> str:
        """The status column of --dry-run, e.g. `interrupted at step 300: resume`."""
        text = {
            "pending": "pending",
            "interrupted": f"interrupted at step {self.steps}: resume",
            "trained": f"trained ({self.steps} steps): evaluate",
            "done": "done: skip",
        }[self.state]
        if self.busy_pid is not None:
            text += f" (running as pid {self.busy_pid})"
        elif self.error and self.state != "done":
            text += f" (last attempt failed: {self.error})"
        return text

    def to_json(self) -> dict[str, Any]:
        """The run's entry in suite.json."""
        return {
            "state": self.state,
            "steps": self.steps,
            "minutes": None if self.minutes is None else round(self.minutes, 2),
            "error": self.error,
            "eval": self.summary,
        }


def run_status(out: Path, run: RunSpec, budget: Budget) -> RunStatus:
    """The run's state from its folder and its record (reads only)."""
    paths = RunPaths(out, run.name)
    record = RunRecord.load(paths.record)
    busy = _busy_pid(paths)
    model, minutes = last_model(paths.run_dir), saved_minutes(paths.run_dir)
    steps = saved_steps(model) if model is not None else None
    wall = minutes[0] if minutes is not None else None
    if paths.eval_json.is_file():
        return RunStatus("done", steps, wall, record.error, busy, _eval_summary(paths.eval_json))
    if model is None:
        return RunStatus("pending", None, None, record.error, busy)
    finished = steps is not None and _limit_reached(paths, steps, budget)
    return RunStatus("trained" if finished else "interrupted", steps, wall, record.error, busy)


def _eval_summary(path: Path) -> dict[str, Any] | None:
    try:
        overall = json.loads(path.read_text())["overall"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return {key: overall.get(key) for key in EVAL_SUMMARY_KEYS}


def _busy_pid(paths: RunPaths) -> int | None:
    """The pid of a live process still working on this run (left by a suite that was killed), else None."""
    try:
        data = json.loads(paths.pid.read_text())
        pid, host = int(data["pid"]), data["host"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if host != socket.gethostname():
        return None
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return None
    return pid if str(paths.run_dir) in cmdline else None
