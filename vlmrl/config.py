"""Typed experiment configuration: YAML in, validated objects out, one clear line on any mistake.

A config file is a YAML mapping whose sections mirror the rooms (`env`, `carla`, `vlm`, `reward`).
`--set a.b=value` overrides any key; values are parsed as YAML scalars (`--set env.traffic=dense`).
Unknown keys, wrong types and missing files raise `UserError` naming the file and the key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from vlmrl.errors import UserError

CONFIG_DIR = Path(__file__).parent / "configs"


class Section(BaseModel):
    """Base of every config section: unknown keys are errors, assignments are validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class EnvConfig(Section):
    """Which world, which town, how much traffic."""

    world: Literal["sim", "carla"] = "sim"
    map: str = Field("grid_small", description="a shipped town's name or a path to an .xodr file")
    traffic: Literal["empty", "regular", "dense"] = "regular"


class CarlaConfig(Section):
    """Where a CARLA server listens (used when `env.world: carla`, and by `vlmrl doctor`)."""

    host: str = "127.0.0.1"
    port: int = Field(2000, ge=1, le=65535)
    timeout_s: float = Field(10.0, gt=0)


class VlmConfig(Section):
    """The vision-language model and the contrasting language goals."""

    model: str = Field(
        "ViT-bigG-14/laion2b_s39b_b160k", description="open_clip name/pretrained, hf-hub:, file or folder"
    )
    positive_goal: str = "The road is clear with no car accidents"
    negative_goal: str = "Two cars have collided with each other on the road"
    batch_size: int = Field(64, ge=1)
    device: str = "auto"


class RewardConfig(Section):
    """The reward method (a registered name) and its parameters."""

    method: str = "vlm_rl"
    params: dict[str, Any] = Field(default_factory=dict)


class ExperimentConfig(Section):
    """A whole experiment."""

    name: str = "experiment"
    seed: int = 0
    env: EnvConfig = Field(default_factory=EnvConfig)
    carla: CarlaConfig = Field(default_factory=CarlaConfig)
    vlm: VlmConfig = Field(default_factory=VlmConfig)
    reward: RewardConfig = Field(default_factory=RewardConfig)


def resolve_config_path(name_or_path: str) -> Path:
    """A shipped config's name (`vlm_rl`) or a YAML file path."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or path.exists():
        if not path.is_file():
            raise UserError(
                f"config file {path} not found: give a YAML file or one of: {', '.join(list_configs())}"
            )
        return path
    shipped = CONFIG_DIR / f"{name_or_path}.yaml"
    if not shipped.is_file():
        raise UserError(
            f"unknown config {name_or_path!r}: use one of {', '.join(list_configs())} or a YAML file path"
        )
    return shipped


def list_configs() -> list[str]:
    """Names of the configs shipped in the package."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def load_config(name_or_path: str | None = None, overrides: list[str] | None = None) -> ExperimentConfig:
    """Load, override and validate a config; `None` gives the defaults."""
    source = "defaults"
    data: dict[str, Any] = {}
    if name_or_path is not None:
        path = resolve_config_path(name_or_path)
        source = str(path)
        try:
            loaded = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}" if mark else ""
            raise UserError(f"config {source}: not valid YAML{where}: fix the syntax") from None
        if loaded is not None and not isinstance(loaded, dict):
            raise UserError(f"config {source}: expected a mapping of sections at the top level")
        data = loaded or {}
    for override in overrides or []:
        apply_override(data, override)
    return validate_config(data, source)


def apply_override(data: dict[str, Any], override: str) -> None:
    """Apply one `a.b=value` override in place (the value is parsed as a YAML scalar)."""
    key, sep, raw = override.partition("=")
    if not sep or not key or any(not part for part in key.split(".")):
        raise UserError(f"--set {override!r}: expected KEY=VALUE with a dotted key, e.g. env.traffic=dense")
    try:
        value = yaml.safe_load(raw) if raw else ""
    except yaml.YAMLError:
        value = raw
    node = data
    *parents, leaf = key.split(".")
    for part in parents:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise UserError(f"--set {override!r}: {part!r} is a value, not a section")
        node = child
    node[leaf] = value


def validate_config(data: dict[str, Any], source: str = "config") -> ExperimentConfig:
    """Validate a plain mapping into an `ExperimentConfig`, reporting the first problem in one line."""
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as exc:
        raise UserError(f"config {source}: {describe_validation_error(exc)}") from None


def describe_validation_error(exc: ValidationError) -> str:
    """One line for the first error pydantic found: the dotted key and what was expected."""
    first = exc.errors()[0]
    key = ".".join(str(part) for part in first["loc"]) or "(top level)"
    if first["type"] == "extra_forbidden":
        return f"unknown key {key!r}: remove it or check its spelling"
    got = first.get("input")
    shown = repr(got) if not isinstance(got, dict) else "a mapping"
    return f"key {key!r}: {first['msg'].lower()} (got {shown})"


def dump_config(config: ExperimentConfig) -> str:
    """The fully resolved config as YAML (saved in every run folder)."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
