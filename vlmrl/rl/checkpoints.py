"""Trained policies on disk: `RUN_DIR|CHECKPOINT [best|last|STEP]` -> (config, model file), and loading.

A run folder (vlmrl/rl/training.py) holds `config.yaml`, `last/model.zip`, `checkpoints/model_N_steps.zip`
and, once training selects checkpoints on validation routes, `best/model.zip`. A checkpoint file given
directly gets its config from the run folder it lives in. Every failure (missing or corrupt file, a saved
config that no longer validates, a policy built for other observations) is one UserError line.
"""

from __future__ import annotations

import hashlib
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlmrl.config import ExperimentConfig, load_config
from vlmrl.core.errors import UserError
from vlmrl.rl.training import CONFIG_FILE, LAST_DIR

BEST_DIR = "best"
CHECKPOINTS_DIR = "checkpoints"
MODEL_FILE = "model.zip"
STEP_FILE = re.compile(r"^model_(\d+)_steps\.zip$")


@dataclass(frozen=True)
class Checkpoint:
    """A resolved checkpoint: its run folder, the run's config, the model file and which one it is."""

    run_dir: Path
    config: ExperimentConfig
    model_path: Path
    which: str  # "best", "last", "step N" or "file"

    def describe(self) -> dict[str, Any]:
        """What eval.json records about it (absolute paths and the file's sha256)."""
        return {
            "path": str(self.model_path),
            "sha256": file_sha256(self.model_path),
            "which": self.which,
            "run_dir": str(self.run_dir),
            "algo": self.config.algo.name,
        }


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def saved_steps(run_dir: Path) -> list[int]:
    """The env steps of the run's periodic checkpoints, ascending."""
    folder = run_dir / CHECKPOINTS_DIR
    found = (STEP_FILE.match(p.name) for p in folder.iterdir()) if folder.is_dir() else ()
    return sorted(int(m.group(1)) for m in found if m)


def resolve_checkpoint(target: str | Path, which: str | None = None) -> Checkpoint:
    """A run folder (with `which`: best, last or a step; default best if recorded, else last) or a
    checkpoint .zip inside a run folder; UserError, naming what is missing, otherwise."""
    path = Path(target).expanduser().resolve()
    if not path.exists():
        raise UserError(f"{target} not found: give a run folder (runs/NAME) or a checkpoint .zip")
    if path.is_dir():
        if not (path / CONFIG_FILE).is_file():
            raise UserError(f"{target} is not a run folder: it has no {CONFIG_FILE}")
        model_path, label = _pick(path, which)
        run_dir = path
    else:
        if which is not None:
            raise UserError(
                f"--checkpoint picks a checkpoint inside a run folder, but {target} is a file: drop it"
            )
        run_dir = _run_dir_of(path)
        model_path, label = path, _label_of(path, run_dir)
    _check_zip(model_path)
    return Checkpoint(run_dir, _run_config(run_dir), model_path, label)


def _pick(run_dir: Path, which: str | None) -> tuple[Path, str]:
    best, last = run_dir / BEST_DIR / MODEL_FILE, run_dir / LAST_DIR / MODEL_FILE
    if which is None:
        which = "best" if best.is_file() else "last"
    if which == "best":
        if not best.is_file():
            raise UserError(
                f"run {run_dir} has no {BEST_DIR}/{MODEL_FILE}: training with validation did not record a "
                "best checkpoint; use --checkpoint last or a step"
            )
        return best, "best"
    if which == "last":
        if not last.is_file():
            raise UserError(f"run {run_dir} has no {LAST_DIR}/{MODEL_FILE}: it never saved a checkpoint")
        return last, "last"
    if not which.isdigit():
        raise UserError(f"--checkpoint {which!r}: use best, last or a step count such as 10000")
    step = int(which)
    model = run_dir / CHECKPOINTS_DIR / f"model_{step}_steps.zip"
    if not model.is_file():
        steps = saved_steps(run_dir)
        have = ", ".join(str(s) for s in steps) if steps else "none"
        raise UserError(f"run {run_dir} has no checkpoint at step {step}: its steps are {have} (or last)")
    return model, f"step {step}"


def _run_dir_of(model_path: Path) -> Path:
    """The run folder of a checkpoint file: next to it, or one up (last/, best/, checkpoints/)."""
    for folder in (model_path.parent, model_path.parent.parent):
        if (folder / CONFIG_FILE).is_file():
            return folder
    raise UserError(
        f"checkpoint {model_path} has no {CONFIG_FILE} next to it or one folder up: evaluate it from its "
        "run folder, or copy the run's config.yaml next to it"
    )


def _label_of(model_path: Path, run_dir: Path) -> str:
    relative = model_path.relative_to(run_dir).as_posix()
    match = STEP_FILE.match(model_path.name)
    if relative == f"{BEST_DIR}/{MODEL_FILE}":
        return "best"
    if relative == f"{LAST_DIR}/{MODEL_FILE}":
        return "last"
    return f"step {match.group(1)}" if match else "file"


def _check_zip(model_path: Path) -> None:
    if not zipfile.is_zipfile(model_path):
        raise UserError(f"checkpoint {model_path} is not a valid zip file (corrupt or truncated?)")


def _run_config(run_dir: Path) -> ExperimentConfig:
    try:
        return load_config(str(run_dir / CONFIG_FILE))
    except UserError as exc:
        raise UserError(f"run {run_dir}: its saved config no longer validates: {exc}") from None


def load_policy_model(model_path: str | Path, algo: str, device: str = "cpu") -> Any:
    """The SB3 model (`algo`: sac or ppo, the run's algo.name), without its replay or rollout storage."""
    from stable_baselines3 import PPO, SAC

    try:
        if algo == "sac":
            return SAC.load(model_path, device=device, buffer_size=1)
        return PPO.load(model_path, device=device, n_steps=1)
    except Exception as exc:  # SB3 raises anything from zip, pickle, torch or the policy's constructor
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise UserError(
            f"checkpoint {model_path} could not be loaded as {algo.upper()} "
            f"(the run's algo.name): {type(exc).__name__}: {reason}"
        ) from None


def describe_space(space: Any) -> str:
    """A one-line description of a gymnasium space: `key shape dtype` per Dict entry."""
    subspaces = getattr(space, "spaces", None)
    if isinstance(subspaces, dict):
        return ", ".join(f"{key} {describe_space(sub)}" for key, sub in subspaces.items())
    return f"{tuple(getattr(space, 'shape', ()) or ())} {getattr(space, 'dtype', '')}".strip()


def check_spaces(model: Any, env: Any, model_path: str | Path, where: str) -> None:
    """UserError unless the model's observation and action spaces are the env's."""
    for name in ("observation_space", "action_space"):
        expected, actual = getattr(model, name), getattr(env, name)
        if expected != actual:
            raise UserError(
                f"checkpoint {model_path} was trained for {name.replace('_', ' ')} "
                f"[{describe_space(expected)}] but {where} gives [{describe_space(actual)}]: "
                "evaluate it with the observation settings it was trained with"
            )
