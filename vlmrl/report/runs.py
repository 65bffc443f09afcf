"""Training runs for a report: found in run folders or suites, loaded, grouped by method.

A run folder holds `config.yaml` (and usually `progress.csv`, `validation.csv`, `eval/eval.json`); a
suite is a folder whose depth-1 subfolders include run folders. Runs are grouped by method (the config's
`name`) and, where runs of one name differ in a config key that defines the experiment (anything but
the seed and the bookkeeping keys in `IGNORED_KEYS`), by those keys too; the runs of a group are its
seeds, the repeats that the tables average over.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vlmrl.config import ExperimentConfig, load_config
from vlmrl.core.errors import UserError
from vlmrl.rl.training import CONFIG_FILE, VALIDATION_FILE

PROGRESS_FILE = "progress.csv"
EVAL_FILE = Path("eval") / "eval.json"
EVAL_FORMAT = "vlmrl-eval/1"
# Config keys that do not change what is learnt: the seed (the repeat itself) and how a run is executed,
# logged or checkpointed. `profile.*` is left out because its changes are already in the algo.* keys.
IGNORED_KEYS = (
    "name",
    "seed",
    "carla.",
    "profile.",
    "vlm.device",
    "vlm.batch_size",
    "train.device",
    "train.n_envs",
    "train.torch_threads",
    "train.labeller_threads",
    "train.labeller_queue",
    "train.checkpoint_every",
    "train.log_every",
    "train.validate_every",
    "train.validation_routes",
    "train.validation_seeds",
    "train.metrics_window",
)


@dataclass
class Run:
    """One training run: its folder, config, and whatever it logged or was evaluated on."""

    path: Path
    config: ExperimentConfig
    progress: dict[str, np.ndarray] | None = None
    validation: dict[str, np.ndarray] | None = None
    evaluation: dict[str, Any] | None = None

    @property
    def seed(self) -> int:
        """The run's training seed."""
        return self.config.seed

    @property
    def eval_path(self) -> Path:
        """Where `vlmrl eval` wrote this run's eval.json by default."""
        return self.path / EVAL_FILE

    def flat_config(self) -> dict[str, Any]:
        """The config as dotted keys, for grouping runs by what differs."""
        return flatten(self.config.model_dump(mode="json"))


@dataclass
class Group:
    """The runs of one method (and setting): its label as the paper writes it, and its seeds."""

    label: str
    name: str  # the config's name, e.g. vlm_rl
    reward_method: str
    needs_vlm: bool
    distinct: dict[str, Any] = field(default_factory=dict)  # config keys that set it apart from its namesakes
    runs: list[Run] = field(default_factory=list)

    @property
    def seeds(self) -> list[int]:
        """The seeds of the group's runs."""
        return [run.seed for run in self.runs]

    @property
    def slug(self) -> str:
        """A file-name-safe form of the label."""
        text = "".join(c if c.isalnum() or c in "-_" else "_" for c in self.label)
        return "_".join(part for part in text.split("_") if part) or "method"


def flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"a": {"b": 1}} -> {"a.b": 1}; lists and other values stay as they are."""
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict) and value:
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def is_run_dir(path: Path) -> bool:
    """True for a folder holding a run's config.yaml."""
    return path.is_dir() and (path / CONFIG_FILE).is_file()


def find_runs(inputs: Sequence[str | Path]) -> list[Path]:
    """The run folders that the inputs name (a run, or a suite of runs one level down), in input order,
    each once; UserError for a path that is neither, or when no run is found."""
    if not inputs:
        raise UserError("no input: give run folders (with config.yaml) or a suite folder of them")
    found: list[Path] = []
    for item in inputs:
        path = Path(item).expanduser()
        if not path.exists():
            raise UserError(f"{item} not found: give a run folder (with {CONFIG_FILE}) or a suite of them")
        if not path.is_dir():
            raise UserError(f"{item} is a file: give a run folder (with {CONFIG_FILE}) or a suite of them")
        if is_run_dir(path):
            found.append(path.resolve())
            continue
        children = sorted(child for child in path.iterdir() if is_run_dir(child))
        if not children:
            raise UserError(
                f"{item} is neither a run folder (no {CONFIG_FILE}) nor a suite (no subfolder has one)"
            )
        found.extend(child.resolve() for child in children)
    unique = list(dict.fromkeys(found))
    return unique


def load_run(path: Path) -> Run:
    """The run's config (UserError if it no longer validates) and its logs and evaluation, if any."""
    try:
        config = load_config(str(path / CONFIG_FILE))
    except UserError as exc:
        raise UserError(f"run {path}: its config.yaml does not validate: {exc}") from None
    run = Run(path=path, config=config)
    if (path / PROGRESS_FILE).is_file():
        run.progress = read_csv_columns(path / PROGRESS_FILE)
    if (path / VALIDATION_FILE).is_file():
        run.validation = read_csv_columns(path / VALIDATION_FILE)
    if run.eval_path.is_file():
        run.evaluation = read_eval(run.eval_path)
    return run


def read_csv_columns(path: Path) -> dict[str, np.ndarray] | None:
    """A CSV of numbers as float columns (empty or non-numeric cells NaN); None when it has no rows."""
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        return None
    return {key: np.array([_number(row.get(key)) for row in rows]) for key in rows[0]}


def _number(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


def read_eval(path: Path) -> dict[str, Any]:
    """eval.json, checked for the format `vlmrl eval` writes (UserError otherwise)."""
    try:
        document = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{path} is not readable JSON ({type(exc).__name__}): re-run vlmrl eval") from None
    if not isinstance(document, dict) or document.get("format") != EVAL_FORMAT:
        raise UserError(f"{path} is not a {EVAL_FORMAT} document: re-run vlmrl eval on the run")
    return document


def method_label(config: ExperimentConfig) -> tuple[str, bool]:
    """(the method's name as the paper writes it, whether it needs a VLM) for a run's config."""
    from vlmrl.rewards import REGISTRY

    cls = REGISTRY.get(config.reward.method)
    base = cls.paper_name if cls is not None else config.reward.method
    needs_vlm = bool(cls.needs_vlm) if cls is not None else False
    algo = config.algo.name
    if config.name == config.reward.method:
        return base, needs_vlm
    if config.name == f"{config.reward.method}_{algo}":
        return f"{base}-{algo.upper()}", needs_vlm
    return f"{base} ({config.name})", needs_vlm


def _ignored(key: str) -> bool:
    return any(key == item or (item.endswith(".") and key.startswith(item)) for item in IGNORED_KEYS)


def group_runs(runs: list[Run]) -> list[Group]:
    """Groups by config name, split further by the experiment keys in which runs of one name differ;
    ordered by first appearance, runs within a group by seed."""
    by_name: dict[str, list[Run]] = {}
    for run in runs:
        by_name.setdefault(run.config.name, []).append(run)
    groups: list[Group] = []
    for name, members in by_name.items():
        flats = [run.flat_config() for run in members]
        keys = sorted({key for flat in flats for key in flat if not _ignored(key)})
        differing = [k for k in keys if len({json.dumps(f.get(k), sort_keys=True) for f in flats}) > 1]
        split: dict[str, list[Run]] = {}
        for run, flat in zip(members, flats, strict=True):
            split.setdefault(json.dumps([flat.get(k) for k in differing]), []).append(run)
        for key, part in split.items():
            label, needs_vlm = method_label(part[0].config)
            distinct = dict(zip(differing, json.loads(key), strict=True))
            if distinct:
                label += " [" + ", ".join(f"{k}={_short(v)}" for k, v in distinct.items()) + "]"
            groups.append(
                Group(
                    label=label,
                    name=name,
                    reward_method=part[0].config.reward.method,
                    needs_vlm=needs_vlm,
                    distinct=distinct,
                    runs=sorted(part, key=lambda r: (r.seed, str(r.path))),
                )
            )
    _unique_labels(groups)
    return groups


def _short(value: Any) -> str:
    return json.dumps(value) if isinstance(value, list | dict) else str(value)


def _unique_labels(groups: list[Group]) -> None:
    """Two groups never share a label (e.g. two configs named alike in different suites)."""
    seen: dict[str, int] = {}
    for group in groups:
        count = seen.get(group.label, 0)
        seen[group.label] = count + 1
        if count:
            group.label = f"{group.label} #{count + 1}"
