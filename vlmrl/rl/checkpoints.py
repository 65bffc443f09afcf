"""Trained policies on disk: `RUN_DIR|CHECKPOINT [best|last|STEP]` -> (config, model file), loading, and
what `vlmrl train --resume` needs, checked before anything is touched.

A run folder (vlmrl/rl/training.py) holds `config.yaml`, `last/` (model.zip, trainer.json and, for SAC,
replay_buffer/), `checkpoints/model_N_steps.zip` and, once training selects checkpoints on validation
routes, `best/model.zip`. A checkpoint file given directly gets its config from the run folder it lives
in. Every failure (missing or corrupt file, a saved config that no longer validates, a policy built for
other observations) is one UserError line. Folders such as `last/` are replaced whole (`replace_folder`),
so a crash while one is written leaves the previous one readable.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import shutil
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlmrl.config import ExperimentConfig, load_config
from vlmrl.core.errors import UserError

CONFIG_FILE = "config.yaml"
LAST_DIR = "last"
BEST_DIR = "best"
CHECKPOINTS_DIR = "checkpoints"
MODEL_FILE = "model.zip"
TRAINER_FILE = "trainer.json"  # in last/: the episode tracker's state and the training clock
REPLAY_DIR = "replay_buffer"  # in last/ (SAC): LabelledReplayBuffer.save_to's .npy files and buffer.json
REPLAY_META = "buffer.json"
STEP_FILE = re.compile(r"^model_(\d+)_steps\.zip$")
OLD_SUFFIX = ".old"  # `last.old/`: the previous folder while `replace_folder` swaps a new one in


def replace_folder(staging: Path, target: Path) -> None:
    """Swap the complete folder `staging` in as `target`: target -> target.old, staging -> target, then
    drop target.old. A crash between the two renames leaves target.old, which `recover_folder` restores."""
    recover_folder(target)
    old = target.with_name(target.name + OLD_SUFFIX)
    shutil.rmtree(old, ignore_errors=True)
    if target.exists():
        target.rename(old)
    staging.rename(target)
    shutil.rmtree(old, ignore_errors=True)


def recover_folder(target: Path) -> None:
    """Put back `target` from target.old when a crash cut `replace_folder` between its renames."""
    old = target.with_name(target.name + OLD_SUFFIX)
    if not target.exists() and old.is_dir():
        old.rename(target)


def last_model(run_dir: Path) -> Path | None:
    """The run's last/model.zip (or last.old/model.zip, when a crash cut the swap of last/), else None;
    reads only."""
    for folder in (LAST_DIR, LAST_DIR + OLD_SUFFIX):
        model = run_dir / folder / MODEL_FILE
        if model.is_file():
            return model
    return None


def model_steps(model_path: Path) -> int:
    """`num_timesteps` of an SB3 checkpoint whose every entry passes its CRC; UserError if it is damaged."""
    try:
        return _read_steps(model_path)
    except _Damaged as exc:
        raise UserError(
            f"checkpoint {model_path} is not a valid zip file (corrupt or truncated?): {exc}"
        ) from None


class _Damaged(Exception):
    """A file that is missing or cannot be read as what it should be; the message says why."""


def _reason(exc: BaseException) -> str:
    if isinstance(exc, FileNotFoundError):
        return "missing"
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _read_steps(model_path: Path) -> int:
    try:
        with zipfile.ZipFile(model_path) as archive:
            broken = archive.testzip()
            if broken is not None:
                raise ValueError(f"entry {broken} fails its checksum")
            return int(json.loads(archive.read("data"))["num_timesteps"])
    except (OSError, EOFError, ValueError, KeyError, TypeError, zipfile.BadZipFile, zlib.error) as exc:
        raise _Damaged(_reason(exc)) from None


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
    model_steps(model_path)
    return Checkpoint(run_dir, _run_config(run_dir), model_path, label)


def _pick(run_dir: Path, which: str | None) -> tuple[Path, str]:
    best, last = run_dir / BEST_DIR / MODEL_FILE, last_model(run_dir)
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
        if last is None:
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


def _run_config(run_dir: Path) -> ExperimentConfig:
    try:
        return load_config(str(run_dir / CONFIG_FILE))
    except UserError as exc:
        raise UserError(f"run {run_dir}: its saved config no longer validates: {exc}") from None


@dataclass(frozen=True)
class ResumePoint:
    """What `vlmrl train --resume` continues from, every file checked: the run's config (with --steps
    applied), the step of last/model.zip, and from last/trainer.json the episode tracker's state and the
    training minutes (wall, CPU) spent so far, which time budgets count on from."""

    run_dir: Path
    config: ExperimentConfig
    steps: int
    tracker: dict[str, Any]
    minutes: float
    cpu_minutes: float


def check_resume(
    run_dir: Path, total_steps: int | None = None, budgets: list[str] | None = None
) -> ResumePoint:
    """Every file `--resume` reads, checked before anything is written (only a folder swap that a crash
    cut is undone), and that there is training left to do; one UserError naming what is wrong otherwise.
    `total_steps` is --steps, which replaces the saved train.total_steps, and `budgets` the overrides of
    --minutes / --cpu-minutes ("train.budget_minutes=M"), which replace the saved time budgets."""
    last = run_dir / LAST_DIR
    recover_folder(last)
    if not (last / MODEL_FILE).is_file():
        raise UserError(f"nothing to resume in {run_dir}: it has no {LAST_DIR}/{MODEL_FILE} checkpoint")
    try:
        steps_flag = [f"train.total_steps={total_steps}"] if total_steps is not None else []
        config = load_config(str(run_dir / CONFIG_FILE), [*steps_flag, *(budgets or [])])
    except UserError as exc:
        raise _cannot_resume(run_dir, CONFIG_FILE, str(exc)) from None
    try:
        steps = _read_steps(last / MODEL_FILE)
    except _Damaged as exc:
        raise _cannot_resume(run_dir, f"{LAST_DIR}/{MODEL_FILE}", str(exc)) from None
    try:
        tracker, minutes, cpu_minutes = _trainer_state(json.loads((last / TRAINER_FILE).read_text()))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise _cannot_resume(run_dir, f"{LAST_DIR}/{TRAINER_FILE}", _reason(exc)) from None
    if config.algo.name == "sac":
        _check_replay(run_dir, last / REPLAY_DIR)
    _check_work_left(run_dir, config, steps, total_steps, minutes, cpu_minutes)
    return ResumePoint(run_dir, config, steps, tracker, minutes, cpu_minutes)


def saved_minutes(run_dir: Path) -> tuple[float, float] | None:
    """(wall, CPU) training minutes recorded with the run's last checkpoint, None if unreadable; reads only."""
    model = last_model(run_dir)
    if model is None:
        return None
    try:
        _, minutes, cpu_minutes = _trainer_state(json.loads((model.parent / TRAINER_FILE).read_text()))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return minutes, cpu_minutes


def trainer_document(tracker: dict[str, Any], minutes: float, cpu_minutes: float) -> dict[str, Any]:
    """last/trainer.json: the episode tracker's state and the training minutes (wall, CPU) spent."""
    return {"tracker": tracker, "clock": {"minutes": minutes, "cpu_minutes": cpu_minutes}}


def _trainer_state(saved: Any) -> tuple[dict[str, Any], float, float]:
    """(tracker state, minutes, CPU minutes) of a trainer.json; one written before the clock was saved
    (the tracker's state alone) resumes its clock from zero."""
    if not isinstance(saved, dict):
        raise TypeError("not a JSON object")
    if "tracker" not in saved and "episodes" in saved:
        saved = trainer_document(saved, 0.0, 0.0)
    tracker, clock = saved["tracker"], saved["clock"]
    if not (isinstance(tracker["recent"], list) and isinstance(tracker["accumulators"], list)):
        raise TypeError("tracker.recent and tracker.accumulators must be lists")
    int(tracker["episodes"])
    minutes, cpu_minutes = float(clock["minutes"]), float(clock["cpu_minutes"])
    if not all(math.isfinite(v) and v >= 0 for v in (minutes, cpu_minutes)):
        raise ValueError(f"clock minutes {minutes}, {cpu_minutes} are not finite and >= 0")
    return tracker, minutes, cpu_minutes


def _check_replay(run_dir: Path, folder: Path) -> None:
    """UserError unless the saved replay buffer's counters parse and each of its arrays is whole."""
    meta_name = f"{LAST_DIR}/{REPLAY_DIR}/{REPLAY_META}"
    try:
        meta = json.loads((folder / REPLAY_META).read_text())
        used = meta.get("rows_used")
        names = list(meta["arrays"]) if "arrays" in meta else sorted(p.stem for p in folder.glob("*.npy"))
        expected = {name: meta.get("rows", {}).get(name, used) for name in names}
        int(meta["rows_added"]), int(meta["pos"]), int(meta["n_envs"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise _cannot_resume(run_dir, meta_name, _reason(exc)) from None
    import numpy as np

    for name in names:
        try:
            rows = len(np.load(folder / f"{name}.npy", mmap_mode="r"))
        except (OSError, ValueError, EOFError) as exc:
            raise _cannot_resume(run_dir, f"{LAST_DIR}/{REPLAY_DIR}/{name}.npy", _reason(exc)) from None
        if expected[name] is not None and rows != expected[name]:
            raise _cannot_resume(
                run_dir,
                f"{LAST_DIR}/{REPLAY_DIR}/{name}.npy",
                f"{rows} rows where {meta_name} says {expected[name]}",
            )


def _check_work_left(
    run_dir: Path, config: ExperimentConfig, steps: int, asked: int | None, minutes: float, cpu_minutes: float
) -> None:
    """UserError when the checkpoint already reached the run's steps or spent its time budget."""
    reached = limit_reached(config, steps, minutes, cpu_minutes)
    if reached is None:
        return
    if reached == "train.total_steps":
        given = (
            f"--steps {asked}" if asked is not None else f"its train.total_steps ({config.train.total_steps})"
        )
        raise UserError(
            f"run {run_dir} is already at step {steps}, so {given} leaves nothing to train: "
            f"pass --steps N with N above {steps} to train on"
        )
    spent = minutes if reached == "train.budget_minutes" else cpu_minutes
    flag = "--minutes" if reached == "train.budget_minutes" else "--cpu-minutes"
    raise UserError(
        f"run {run_dir} has spent its time budget ({spent:.2f} minutes of {reached}={_budget(config, reached):g}): "
        f"pass {flag} M with M above {spent:.2f} to train on"
    )


def limit_reached(config: ExperimentConfig, steps: int, minutes: float, cpu_minutes: float) -> str | None:
    """The config key whose limit a checkpoint at `steps` with these training minutes (wall, CPU) has
    reached (train.total_steps, train.budget_minutes or train.budget_cpu_minutes), or None."""
    if steps >= config.train.total_steps:
        return "train.total_steps"
    for spent, key in ((minutes, "train.budget_minutes"), (cpu_minutes, "train.budget_cpu_minutes")):
        budget = _budget(config, key)
        if budget is not None and spent >= budget:
            return key
    return None


def _budget(config: ExperimentConfig, key: str) -> float | None:
    return config.train.budget_minutes if key == "train.budget_minutes" else config.train.budget_cpu_minutes


def _cannot_resume(run_dir: Path, name: str, reason: str) -> UserError:
    state = "missing" if reason == "missing" else f"damaged ({reason})"
    return UserError(
        f"cannot resume {run_dir}: its {name} is {state}; start afresh with another --run-dir "
        f"(its {CHECKPOINTS_DIR}/ models can still be evaluated with `vlmrl eval {run_dir} --checkpoint STEP`)"
    )


def load_policy_model(model_path: str | Path, algo: str, device: str = "cpu") -> Any:
    """The SB3 model (`algo`: sac or ppo, the run's algo.name), without its replay or rollout storage; on a
    CPU that would emulate bf16 its extractor runs in fp32 (a batch-1 forward took 33 ms in emulated bf16
    against 4 ms on an AVX2 CPU; the weights are fp32 either way)."""
    from stable_baselines3 import PPO, SAC

    from vlmrl.rl.extractor import set_autocast_bf16, use_channels_last
    from vlmrl.vlm.torch_encoder import cpu_supports_bf16

    try:
        model = (
            SAC.load(model_path, device=device, buffer_size=1)
            if algo == "sac"
            else PPO.load(model_path, device=device, n_steps=1)
        )
    except Exception as exc:  # SB3 raises anything from zip, pickle, torch or the policy's constructor
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise UserError(
            f"checkpoint {model_path} could not be loaded as {algo.upper()} "
            f"(the run's algo.name): {type(exc).__name__}: {reason}"
        ) from None
    if model.device.type == "cpu" and not cpu_supports_bf16():
        set_autocast_bf16(model, False)
    use_channels_last(model)
    return model


def checkpoint_actor(model: Any, action_repeat: int = 1) -> Callable[[Any, Any], np.ndarray]:
    """A fresh deterministic actor for one episode, action = actor(env, obs): the model decides on every
    `action_repeat`-th world step and its action is held in between, as it was in training."""
    steps, action = 0, np.zeros(0, dtype=np.float32)

    def act(env: Any, obs: Any) -> np.ndarray:
        nonlocal steps, action
        if steps % action_repeat == 0:
            action = model.predict(obs, deterministic=True)[0]
        steps += 1
        return action

    return act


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
