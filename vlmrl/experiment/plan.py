"""A suite expanded into its grid of runs, with everything that can fail checked before anything is written.

`build_plan` turns (suite, budget, seeds, --set, --out) into a `Plan`: one `RunSpec` per entry and seed,
each config validated, each map and VLM's weights found, the output folder writable, and an existing
suite.json in it written for the same settings. Every failure is one `UserError` line.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from vlmrl.core.errors import UserError
from vlmrl.core.files import check_output_dir
from vlmrl.experiment.suites import SUITES, TRAIN_MAP, Suite, public_suites

MANIFEST = "suite.json"
MANIFEST_FORMAT = "vlmrl-experiment/1"
LOGS_DIR = "logs"
PAPER_STEPS = 1_000_000  # "trained for 1 million steps" (Sec. 5.3)
DEFAULT_SEEDS = 3  # "three different random seeds"
REPO_ROOT = Path(__file__).resolve().parents[2]
RESERVED_KEYS = {
    "seed": "the grid sets each run's seed: use --seeds N",
    "train.budget_minutes": "the suite sets each run's wall-clock budget: use --budget-minutes M",
}


@dataclass(frozen=True)
class Budget:
    """How long each run trains: env steps (the paper's way) or equal wall-clock minutes."""

    kind: str  # "steps" or "minutes"
    value: float

    @property
    def steps(self) -> int | None:
        """Env steps per run (None under a minutes budget)."""
        return int(self.value) if self.kind == "steps" else None

    @property
    def seconds(self) -> float | None:
        """Wall-clock seconds of training per run (None under a steps budget)."""
        return self.value * 60.0 if self.kind == "minutes" else None

    def flag(self) -> str:
        """The command-line flag that asks for this budget."""
        return f"--steps {int(self.value)}" if self.kind == "steps" else f"--budget-minutes {self.value:g}"

    def column(self) -> str:
        """The budget as printed: `600 steps` or `30 min`."""
        return f"{int(self.value)} steps" if self.kind == "steps" else f"{self.value:g} min"

    def to_json(self) -> dict[str, Any]:
        """The budget as suite.json stores it."""
        return {"kind": self.kind, "value": int(self.value) if self.kind == "steps" else self.value}


def make_budget(steps: int | None, minutes: float | None) -> Budget:
    """--steps N or --budget-minutes M (not both); neither: the paper's 1M env steps."""
    if steps is not None and minutes is not None:
        raise UserError(
            "give one budget: --steps N (env steps per run) or --budget-minutes M (wall clock per run), not both"
        )
    if minutes is not None:
        if not math.isfinite(minutes) or minutes <= 0:
            raise UserError(f"--budget-minutes must be a positive number of minutes, got {minutes:g}")
        return Budget("minutes", float(minutes))
    if steps is not None and steps < 1:
        raise UserError(f"--steps must be at least 1, got {steps}")
    return Budget("steps", float(steps if steps is not None else PAPER_STEPS))


@dataclass(frozen=True)
class EvalSpec:
    """How a run's best (else last) checkpoint is tested: the `vlmrl eval` arguments."""

    maps: tuple[str, ...]
    traffic: tuple[str, ...]
    seeds: tuple[int, ...]
    routes: tuple[int, ...] | None = None
    max_steps: int | None = None

    def argv(self) -> list[str]:
        """The `vlmrl eval` arguments after the run folder."""
        args = ["--maps", *self.maps, "--traffic", ",".join(self.traffic)]
        args += ["--seeds", *map(str, self.seeds)]
        if self.routes is not None:
            args += ["--only-routes", *map(str, self.routes)]
        if self.max_steps is not None:
            args += ["--max-steps", str(self.max_steps)]
        return args


@dataclass(frozen=True)
class RunSpec:
    """One training run of the grid and its evaluation."""

    name: str
    paper: str
    config: str
    overrides: tuple[str, ...]
    seed: int
    eval: EvalSpec
    vlm_model: str | None = None  # the VLM it needs (None for expert rewards)

    def to_json(self) -> dict[str, Any]:
        """The run as suite.json's grid stores it."""
        data = asdict(self)
        data["overrides"] = list(self.overrides)
        data["eval"] = {k: list(v) if isinstance(v, tuple) else v for k, v in data["eval"].items()}
        return data


@dataclass(frozen=True)
class Plan:
    """A suite's grid under one budget, and where it is written."""

    suite: str
    suite_def: Suite
    budget: Budget
    seeds: int
    sets: tuple[str, ...]
    out: Path
    runs: tuple[RunSpec, ...]
    not_run: tuple[dict[str, str], ...] = field(default_factory=tuple)

    @property
    def manifest_path(self) -> Path:
        """suite.json in the suite folder."""
        return self.out / MANIFEST

    def identity(self) -> dict[str, Any]:
        """What a restart must repeat: suite, budget, seeds, --set and the grid they give."""
        return {
            "suite": self.suite,
            "budget": self.budget.to_json(),
            "seeds": self.seeds,
            "sets": list(self.sets),
            "grid": [run.to_json() for run in self.runs],
        }

    def flags(self) -> str:
        """The command-line settings of this plan (for messages)."""
        sets = "".join(f" --set {item}" for item in self.sets)
        return f"{self.suite} {self.budget.flag()} --seeds {self.seeds}{sets}"


def build_plan(
    suite_name: str,
    budget: Budget,
    seeds: int = DEFAULT_SEEDS,
    sets: list[str] | tuple[str, ...] = (),
    out: Path | None = None,
    *,
    download_weights: bool = False,
) -> Plan:
    """The checked grid (UserError on any problem; nothing is written). With `download_weights` False
    VLM weights are looked for in the local caches only; True lets a reachable hub fill them in."""
    suite = SUITES.get(suite_name)
    if suite is None:
        raise UserError(f"unknown suite {suite_name!r}: use one of {', '.join(public_suites())}")
    if seeds < 1:
        raise UserError(f"--seeds must be at least 1, got {seeds}")
    sets = tuple(sets)
    for item in sets:
        key = item.partition("=")[0].strip()
        if key in RESERVED_KEYS:
            raise UserError(f"--set {item!r}: {RESERVED_KEYS[key]}")
        if key == "train.total_steps" and budget.kind == "steps":
            raise UserError(f"--set {item!r}: the budget sets train.total_steps: use --steps N")
    out_dir = (out if out is not None else Path("experiments") / suite_name).expanduser().absolute()
    check_out_dir(out_dir)
    runs = tuple(_expand(suite_name, suite, budget, seeds, sets))
    not_run = tuple(
        {"paper": entry.paper, "config": entry.config, "why": entry.missing}
        for entry in suite.entries
        if entry.missing
    )
    check_weights(suite_name, runs, download=download_weights)
    plan = Plan(suite_name, suite, budget, seeds, sets, out_dir, runs, not_run)
    check_manifest(plan)
    return plan


def _expand(name: str, suite: Suite, budget: Budget, seeds: int, sets: tuple[str, ...]) -> Iterator[RunSpec]:
    from vlmrl.config import load_config
    from vlmrl.eval.protocol import EvalSettings
    from vlmrl.maps.source import resolve_map
    from vlmrl.rewards import REGISTRY, reward_method_from_config
    from vlmrl.worlds import check_world

    steps = [f"train.total_steps={budget.steps}"] if budget.steps is not None else []
    for entry in suite.entries:
        if entry.missing:
            continue
        try:
            overrides = _merge((*entry.overrides, *sets))
            base_seed = load_config(entry.config, overrides).seed
        except UserError as exc:
            raise UserError(f"suite {name}, {entry.config}: {exc}") from None
        for k in range(seeds):
            seed = base_seed + k
            run_name = f"{entry.stem}-s{seed}"
            try:
                config = load_config(entry.config, [*overrides, f"seed={seed}", *steps])
                reward_method_from_config(config)
                check_world(config.env.world)
                resolve_map(config.env.map)
                maps = tuple(
                    config.env.map if m == TRAIN_MAP else _map_value(m, "eval map") for m in suite.eval_maps
                )
                for m in maps:
                    resolve_map(m)
                evaluation = EvalSpec(
                    maps, suite.eval_traffic, suite.eval_seeds, suite.eval_routes, suite.eval_max_steps
                )
                EvalSettings(
                    maps=maps,
                    traffic=evaluation.traffic,
                    seeds=evaluation.seeds,
                    route_indices=evaluation.routes,
                    max_steps=evaluation.max_steps,
                    world=config.env.world,
                ).check()
            except UserError as exc:
                raise UserError(f"suite {name}, run {run_name}: {exc}") from None
            method = REGISTRY.get(config.reward.method)
            vlm = config.vlm.model if method is not None and method.needs_vlm else None
            yield RunSpec(run_name, entry.paper, entry.config, overrides, seed, evaluation, vlm)


def _merge(overrides: tuple[str, ...]) -> tuple[str, ...]:
    """KEY=VALUE items, the last one for a key winning (in first-seen order); map paths made absolute."""
    merged: dict[str, str] = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"--set {item!r}: expected KEY=VALUE with a dotted key, e.g. env.traffic=dense")
        merged[key.strip()] = value
    if "env.map" in merged:
        merged["env.map"] = _map_value(merged["env.map"], "env.map")
    return tuple(f"{key}={value}" for key, value in merged.items())


def _map_value(value: str, what: str) -> str:
    """A shipped town's name as is; a path made absolute, found from the working directory or the repo."""
    path = Path(value).expanduser()
    if path.suffix == "" and "/" not in value and "\\" not in value:
        return value
    candidates = [path] if path.is_absolute() else [Path.cwd() / path, REPO_ROOT / path]
    for candidate in candidates:
        if candidate.is_file():
            return str(candidate.resolve())
    where = " or ".join(str(c.parent) for c in candidates)
    raise UserError(
        f"{what} {value} not found (looked in {where}): put the .xodr file there"
        + (" or pass --set env.map=PATH" if what == "env.map" else "")
    )


@contextlib.contextmanager
def _hub_offline(offline: bool) -> Iterator[None]:
    """HF_HUB_OFFLINE=1 for the block (the weights resolver then only reads the local caches)."""
    if not offline:
        yield
        return
    previous = os.environ.get("HF_HUB_OFFLINE")
    os.environ["HF_HUB_OFFLINE"] = "1"
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("HF_HUB_OFFLINE", None)
        else:
            os.environ["HF_HUB_OFFLINE"] = previous


def check_weights(suite_name: str, runs: tuple[RunSpec, ...], *, download: bool) -> None:
    """One UserError naming every VLM whose weights cannot be found (the shipped offline model always can)."""
    from vlmrl.vlm.sandbox import accepts_sandbox

    needed: dict[str, list[str]] = {}
    for run in runs:
        if run.vlm_model is not None and not accepts_sandbox(run.vlm_model):
            configs = needed.setdefault(run.vlm_model, [])
            if run.config not in configs:
                configs.append(run.config)
    if not needed:
        return
    from vlmrl.vlm.weights import locate_model

    missing = []
    with _hub_offline(not download):
        for model, configs in needed.items():
            try:
                locate_model(model)
            except UserError:
                missing.append(f"{model} ({', '.join(configs)})")
    if missing:
        how = (
            "looked in the local caches only" if not download else "not in the local caches, hub unreachable"
        )
        raise UserError(
            f"suite {suite_name} needs VLM weights that are not on this machine: {'; '.join(missing)} ({how}); "
            "download them on a connected machine into the Hugging Face cache (HF_HUB_CACHE) or ~/.cache/clip "
            "and copy that here, or pass a local copy with --set vlm.model=PATH"
        )


def check_out_dir(out: Path) -> None:
    """UserError unless `out` can be created or written, and is empty or a suite folder."""
    check_output_dir(out, "--out")
    if out.is_dir() and not (out / MANIFEST).is_file() and any(out.iterdir()):
        raise UserError(f"--out {out} is not empty and holds no {MANIFEST}: give an empty or new folder")


def read_manifest(path: Path) -> dict[str, Any]:
    """A suite.json (UserError when it is unreadable or not a manifest of this format)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{path} is unreadable ({exc}): move it away to start this suite afresh") from None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise UserError(f"{path} is not a {MANIFEST_FORMAT} suite manifest: give another --out")
    return data


def check_manifest(plan: Plan) -> None:
    """A restart must ask for what the folder's suite.json was written for (one line naming the difference)."""
    if not plan.manifest_path.is_file():
        return
    saved = read_manifest(plan.manifest_path)
    mine = plan.identity()
    theirs = {key: saved.get(key) for key in mine}
    if theirs == mine:
        return
    differs = next(key for key in mine if theirs[key] != mine[key])
    was = saved.get("flags") or "other settings"
    detail = {
        "suite": f"suite {theirs['suite']!r}, not {mine['suite']!r}",
        "budget": f"budget {Budget(**theirs['budget']).flag() if theirs['budget'] else '?'}, not {plan.budget.flag()}",
        "seeds": f"--seeds {theirs['seeds']}, not {plan.seeds}",
        "sets": f"--set {theirs['sets']}, not {list(plan.sets)}",
        "grid": "another grid (the suite's table, a config or a map path changed since)",
    }[differs]
    raise UserError(
        f"{plan.manifest_path} was written for {detail}: rerun `vlmrl experiment {was} --out {plan.out}` "
        "to continue it, or give another --out"
    )
