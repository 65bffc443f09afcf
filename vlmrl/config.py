"""Typed experiment configuration: YAML in, validated objects out, one clear line on any mistake.

A config file is a YAML mapping whose sections mirror the rooms (`env`, `carla`, `vlm`, `reward`).
`--set a.b=value` overrides any key; values are parsed as YAML scalars (`--set env.traffic=dense`).
Unknown keys, wrong types and missing files raise `UserError` naming the file and the key.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StringConstraints,
    ValidationError,
    field_validator,
    model_validator,
)

from vlmrl.core.errors import UserError
from vlmrl.core.vocabulary import TRAFFIC_DENSITIES

# A density name of the vocabulary (empty, regular, dense), checked like a Literal of those names.
TrafficDensity = Literal[tuple(TRAFFIC_DENSITIES)]  # type: ignore[valid-type]

CONFIG_DIR = Path(__file__).parent / "configs"

# The largest seed (`seed`, every command's `--seed`): numpy and torch take 0..2**32-1 and runs add offsets.
MAX_SEED = 2**31 - 1
# The offline model the shipped configs use (vlm.sandbox's name; this layer cannot import it).
DEFAULT_VLM_MODEL = "vlmrl-sandbox-followers"
# The most walkers env.pedestrians may ask for (a town's sidewalks hold a few hundred at walking spacing).
MAX_PEDESTRIANS = 1000
# env.traffic_lights: off (every light green, the paper's setting), observe (drawn and counted), obey (also ends).
TRAFFIC_LIGHT_MODES = ("off", "observe", "obey")
TrafficLightMode = Literal[TRAFFIC_LIGHT_MODES]  # type: ignore[valid-type]


def _not_blank(text: str) -> str:
    """A name or language goal: an empty one would be scored (or run) as if it meant something."""
    if not text.strip():
        raise ValueError("must not be empty")
    return text


def _plain_value(value: Any) -> Any:
    """A free-form value (reward params, profile changes): finite if a number, not empty if text. Text
    such as `-inf` counts as its number: the method's own params model would read it as one."""
    if isinstance(value, str):
        _not_blank(value)
        try:
            number = float(value)
        except ValueError:
            number = 0.0
        if not math.isfinite(number):
            raise ValueError("must be a finite number")
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError("must be a finite number")
    if isinstance(value, dict):
        return {key: _plain_value(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_plain_value(item) for item in value]
    return value


def _device(name: str) -> str:
    """A torch device as configs write it (`auto` picks CUDA when present); torch itself would reject a
    misspelt one only once the model is built."""
    if not re.fullmatch(r"auto|cpu|mps|cuda(:[0-9]+)?", name):
        raise ValueError("must be auto, cpu, mps, cuda or cuda:<index>")
    return name


NonBlank = Annotated[str, AfterValidator(_not_blank)]
Device = Annotated[str, AfterValidator(_device)]
PlainValue = Annotated[Any, AfterValidator(_plain_value)]


class Section(BaseModel):
    """Base of every config section: unknown keys are errors, assignments are validated, and no float
    may be NaN or infinite (either turns every reward or loss into NaN once training runs)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


def _light_mode(value: Any) -> Any:
    """YAML reads a bare `off` (or `on`) as a boolean: it was the word, not a boolean."""
    if isinstance(value, bool):
        return "on" if value else "off"
    return value


class EnvConfig(Section):
    """Which world, which town, how much traffic, whether lights matter, how many walkers."""

    world: Literal["sim", "carla"] = "sim"
    map: NonBlank = Field("grid_small", description="a shipped town's name or a path to an .xodr file")
    traffic: TrafficDensity = "regular"
    traffic_lights: Annotated[TrafficLightMode, BeforeValidator(_light_mode)] = Field(
        "off",
        description="off: every light green, as in the paper; observe: lights cycle, their stop lines are "
        "drawn in the BEV and red-light infractions counted; obey: also ends the episode on one",
    )
    pedestrians: int = Field(
        0, ge=0, le=MAX_PEDESTRIANS, description="walkers on the sidewalks (0: none, as in the paper)"
    )
    stall_time_s: float = Field(
        90.0,
        ge=1.0,  # shorter would end a training episode within a step or two of every stop
        description="a training episode ends STALLED after this long below 1 km/h (the paper's 90 s); "
        "validation and evaluation always use 90 s",
    )
    stall_truncates: bool = Field(
        False,
        description="a training episode that stalls is cut short (truncated: no failure penalty, the "
        "critic bootstraps its value) instead of failing with the terminal penalty, as the paper's does; "
        "off, since on Town02 the agent then learned to stand (docs/results)",
    )
    bev_coverage: bool = Field(
        False,
        description="the BEV draws vehicles and walkers by the share of each pixel they cover (0.16 m "
        "steps) instead of whole pixels (0.625 m steps: gaps to a car ahead up to 0.45 m apart draw the "
        "same mask); the policy's observation, so evaluation always uses the run's",
    )
    training_scenario: NonBlank | None = Field(
        None,
        description="a scenario preset (`vlmrl eval --scenarios`' names, e.g. queue_ahead) that a share of "
        "the training episodes run, in env.traffic; the embedded simulator only",
    )
    training_scenario_share: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="the share of training episodes (drawn at each reset) that run env.training_scenario; "
        "validation and evaluation never do",
    )


class CarlaConfig(Section):
    """A CARLA server (`env.world: carla`, and `vlmrl doctor`): where it listens, how it is started, what it runs.

    Env k of `train.n_envs` uses server port `port + k * port_stride` (or `ports[k]`) and Traffic Manager
    port `its server port + tm_port_offset`, so several servers on one machine never share a port.
    """

    host: str = "127.0.0.1"
    port: int = Field(2000, ge=1, le=65535, description="the first env's server (RPC) port")
    ports: list[Annotated[int, Field(ge=1, le=65535)]] | None = Field(
        None, description="explicit server ports, one per env (default: port + k * port_stride)"
    )
    port_stride: int = Field(
        10, ge=3, description="port distance between parallel envs' servers (a server uses port and port+1)"
    )
    tm_port_offset: int = Field(6000, ge=1, description="Traffic Manager port = server port + this")
    timeout_s: float = Field(10.0, gt=0, description="client timeout of every request and of each tick")
    town: str | None = Field(
        None,
        description="a CARLA level to load (e.g. Town02, with its buildings); default: env.map's OpenDRIVE "
        "through generate_opendrive_world",
    )
    carla_root: str | None = Field(
        None, description="CARLA install to start servers from when none answers (default: $CARLA_ROOT)"
    )
    launch: Literal["auto", "never"] = Field(
        "auto", description="auto: start a server on a local host when none answers and a CARLA root is known"
    )
    startup_timeout_s: float = Field(180.0, gt=0, description="how long a started server may take to answer")
    server_args: list[str] = Field(
        default_factory=list, description="extra arguments for a started server, e.g. -graphicsadapter=1"
    )
    frame_source: Literal["bev", "camera"] = Field(
        "bev", description="the VLM's frame: our BEV rendering, or a top-down RGB camera like the reference's"
    )
    camera_size_px: int = Field(224, ge=16, le=2048, description="the camera frame's width and height")
    sensor_timeout_s: float = Field(10.0, gt=0, description="a camera frame later than this raises")
    reconnect_attempts: int = Field(3, ge=0, description="reconnects after a lost server before giving up")
    hybrid_physics_radius_m: float = Field(50.0, gt=0, description="TM: full physics within this of the ego")
    distance_to_leading_m: float = Field(2.5, ge=0, description="TM: gap background cars keep to a leader")

    def port_for(self, rank: int) -> int:
        """The server port of env `rank` (0-based)."""
        if self.ports is not None:
            if rank >= len(self.ports):
                raise UserError(
                    f"carla.ports lists {len(self.ports)} ports but env {rank} needs one: "
                    "give one port per env (train.n_envs)"
                )
            port = self.ports[rank]
        else:
            port = self.port + rank * self.port_stride
        if port + 1 > 65535 or port + self.tm_port_offset > 65535:
            raise UserError(
                f"env {rank}'s CARLA ports ({port}, streaming {port + 1}, Traffic Manager "
                f"{port + self.tm_port_offset}) exceed 65535: lower carla.port, port_stride or tm_port_offset"
            )
        return port

    def tm_port_for(self, rank: int) -> int:
        """The Traffic Manager port of env `rank`."""
        return self.port_for(rank) + self.tm_port_offset


class VlmConfig(Section):
    """The vision-language model and the contrasting language goals."""

    model: NonBlank = Field(
        DEFAULT_VLM_MODEL,
        description="vlmrl-sandbox, an open_clip ARCH/TAG (e.g. ViT-bigG-14/laion2b_s39b_b160k), hf-hub:, "
        "file or folder",
    )
    positive_goal: NonBlank = "The road is clear with no car accidents"
    negative_goal: NonBlank = "Two cars have collided with each other on the road"
    batch_size: int = Field(64, ge=1)
    device: Device = "auto"


class RewardConfig(Section):
    """The reward method (a registered name) and its parameters."""

    method: NonBlank = "vlm_rl"
    params: dict[str, PlainValue] = Field(default_factory=dict)


# SAC's entropy temperature: learned from `auto` (initial 1.0) or `auto_<initial>`, as SB3 spells it.
AutoEntropy = Annotated[str, StringConstraints(pattern=r"^auto(_[0-9]*\.?[0-9]+)?$")]


class SacConfig(Section):
    """SAC hyper-parameters; defaults are the reference's SAC_CLIP (spec 4.1)."""

    learning_rate: float = Field(1e-4, gt=0, description="start of the quadratic decay schedule")
    learning_rate_final: float = Field(5e-7, ge=0, description="end of the schedule")
    buffer_size: int = Field(100_000, ge=1)
    batch_size: int = Field(256, ge=1)
    learning_starts: int = Field(10_000, ge=0, description="uniform random actions before this step")
    train_freq: int = Field(64, ge=1, description="env steps (per env) between update phases")
    gradient_steps: int = Field(64, ge=1, description="gradient steps per update phase")
    tau: float = Field(0.02, gt=0, le=1)
    ent_coef: float | AutoEntropy = Field("auto", description="a value >= 0, or auto[_initial], learned")
    ent_coef_learning_rate: float | None = Field(
        None,
        gt=0,
        description="constant learning rate of a learned ent_coef; null: the actor's and critic's schedule",
    )
    target_entropy: float = -2.0
    use_sde: bool = True
    log_std_init: float = -3.0
    sde_sample_freq: int = Field(-1, ge=-1, description="-1: new gSDE noise once per rollout")
    shared_encoder: bool = Field(
        False,
        description="one BEV encoder trained by the critic, the actor on its detached features (DrQ-v2's "
        "update: 2 encoder passes forward and 1 backward per gradient step instead of SB3's 5 and 3)",
    )
    n_steps: int = Field(
        1, ge=1, le=100, description="n-step returns for the critic's target (1: SAC's one-step TD target)"
    )
    bev_shift_px: int = Field(
        0,
        ge=0,
        le=8,
        description="random shift of every sampled BEV by up to this many pixels each way, edges repeated "
        "(DrQ's augmentation; the ego is drawn in the BEV, so gaps to other cars are kept); 0: none. "
        "Needs shared_encoder",
    )
    n_critics: int = Field(
        2,
        ge=1,
        le=10,
        description="Q heads (SB3's n_critics); the TD target and the actor take their minimum, so more heads "
        "value states where they disagree lower (the ensemble pessimism of SAC-N, An et al. 2021)",
    )
    crash_share: float = Field(
        0.0,
        ge=0,
        le=0.5,
        description="share of each batch drawn from the last crash_window_steps steps of training episodes "
        "that ended in a collision, the rest uniformly (0: uniform sampling only)",
    )
    crash_window_steps: int = Field(
        30,
        ge=1,
        le=300,
        description="env steps before (and including) a collision that crash_share draws from",
    )

    @field_validator("ent_coef")
    @classmethod
    def _ent_coef_not_negative(cls, value: float | str) -> float | str:
        if isinstance(value, float) and value < 0:
            raise ValueError("must be >= 0, or auto[_initial]")
        return value


class PpoConfig(Section):
    """PPO hyper-parameters; defaults are the reference's (spec 4.1)."""

    learning_rate: float = Field(1e-4, gt=0, description="start of the quadratic decay schedule")
    learning_rate_final: float = Field(1e-6, ge=0, description="end of the schedule")
    n_steps: int = Field(1024, ge=2, description="rollout length per env")
    batch_size: int = Field(64, ge=2)
    n_epochs: int = Field(10, ge=1)
    gae_lambda: float = Field(0.95, ge=0, le=1)
    clip_range: float = Field(0.2, gt=0)
    ent_coef: float = Field(0.05, ge=0)
    vf_coef: float = Field(0.5, ge=0)
    max_grad_norm: float = Field(0.5, gt=0)


class AlgoConfig(Section):
    """The RL algorithm, its policy network and its hyper-parameters."""

    name: Literal["sac", "ppo"] = "sac"
    gamma: float = Field(0.98, gt=0, le=1)
    lr_schedule_power: float = Field(2.0, gt=0, description="lr = final + (start - final) * remaining**power")
    net_arch: list[Annotated[int, Field(ge=1)]] = Field(
        default_factory=lambda: [500, 300], description="policy/value MLP widths"
    )
    features_dim: int = Field(256, ge=1, description="BEV CNN output width")
    cnn_channels: list[Annotated[int, Field(ge=1)]] = Field(
        default_factory=lambda: [8, 16, 32, 64, 128, 256],
        min_length=6,
        max_length=6,
        description="the six BEV conv layers' widths",
    )
    autocast_bf16: bool = Field(False, description="run the feature extractor under bf16 autocast")
    action_repeat: int = Field(
        1,
        ge=1,
        le=16,
        description="world steps each action is held for, in training and evaluation alike (1: a decision "
        "every 1/15 s, as the paper); an env step of training is one decision",
    )
    sac: SacConfig = Field(default_factory=SacConfig)
    ppo: PpoConfig = Field(default_factory=PpoConfig)


class TrainConfig(Section):
    """How long and where a training run goes, and how it logs and checkpoints."""

    total_steps: int = Field(1_000_000, ge=1)
    n_envs: int = Field(1, ge=1, description="environments; more than one run in subprocesses")
    collect_in_worker: bool = Field(
        False,
        description="SAC: the envs and a copy of the actor in a worker process, collecting the next round "
        "(one round stale) while the learner trains on this one; uses a second core (vlmrl.rl.collector). "
        "The cpu profile turns it on for the embedded simulator where the run may use two cores or more",
    )
    device: Device = "auto"
    torch_threads: int = Field(
        1, ge=1, description="learner torch threads (more oversubscribes 2 cores next to the labeller)"
    )
    labeller_threads: int = Field(1, ge=1, description="torch threads of the reward labeller")
    labeller_queue: int = Field(
        1024, ge=1, description="transitions waiting for a reward before the env waits"
    )
    checkpoint_every: int = Field(10_000, ge=1)
    validate_every: int = Field(
        20_000,
        ge=0,
        description="env steps between evaluations on the validation routes at a checkpoint (0: never); "
        "the best checkpoint is kept in best/",
    )
    validation_routes: int = Field(10, ge=1, description="how many of the map's validation routes to drive")
    validation_seeds: list[Annotated[int, Field(ge=0, le=MAX_SEED)]] = Field(
        default_factory=lambda: [0, 1, 2],
        min_length=1,
        description="traffic seeds of the validation episodes, each route driven once per seed (on 11 Town02 "
        "checkpoints, 30 episodes' SR tracked test SR at r 0.78, seed 0 alone at 0.57: docs/results)",
    )
    validate_every_minutes: float | None = Field(
        None,
        gt=0,
        description="also validate every this many minutes of training (validation excluded; CPU minutes "
        "when the only budget is budget_cpu_minutes), and the checkpoint a time budget ends the run with",
    )
    budget_minutes: float | None = Field(
        None, gt=0, description="stop with a checkpoint after this many wall-clock minutes of training"
    )
    budget_cpu_minutes: float | None = Field(
        None,
        gt=0,
        description="stop with a checkpoint after this much CPU time (minutes) of the training process and "
        "of its env subprocesses or collection worker",
    )
    log_every: int = Field(1_000, ge=1, description="env steps between CSV/TensorBoard rows")
    metrics_window: int = Field(100, ge=1, description="episodes the training metrics average over")

    @field_validator("validation_seeds")
    @classmethod
    def _each_seed_once(cls, seeds: list[int]) -> list[int]:
        if len(set(seeds)) != len(seeds):
            raise ValueError("lists a seed twice: give each once")
        return seeds


class ProfileConfig(Section):
    """Which hardware profile sized the update work, and what it changed from the method's file."""

    name: Literal["cpu", "gpu"] = "gpu"
    changes: dict[str, PlainValue] = Field(default_factory=dict)


class ExperimentConfig(Section):
    """A whole experiment."""

    name: NonBlank = "experiment"
    seed: int = Field(0, ge=0, le=MAX_SEED)
    env: EnvConfig = Field(default_factory=EnvConfig)
    carla: CarlaConfig = Field(default_factory=CarlaConfig)
    vlm: VlmConfig = Field(default_factory=VlmConfig)
    reward: RewardConfig = Field(default_factory=RewardConfig)
    algo: AlgoConfig = Field(default_factory=AlgoConfig)
    train: TrainConfig = Field(default_factory=TrainConfig)
    profile: ProfileConfig = Field(default_factory=ProfileConfig)

    @model_validator(mode="after")
    def _labeller_queue_fits_the_replay_buffer(self) -> ExperimentConfig:
        """SAC's replay buffer must hold every transition waiting for a reward plus one row (SB3 keeps
        buffer_size // n_envs rows of n_envs); a longer queue would only fail once the run is built."""
        if self.algo.name == "sac":
            n_envs, queue = self.train.n_envs, self.train.labeller_queue
            limit = (max(self.algo.sac.buffer_size // n_envs, 1) - 1) * n_envs
            if queue >= limit:
                raise ValueError(
                    f"train.labeller_queue ({queue}) must be below {limit}, the replay buffer less one row "
                    f"(algo.sac.buffer_size {self.algo.sac.buffer_size} over train.n_envs {n_envs}): "
                    "lower the queue or raise algo.sac.buffer_size"
                )
        return self

    @model_validator(mode="after")
    def _worker_collection_is_sac(self) -> ExperimentConfig:
        """Only an off-policy learner can train while the next round is collected with older weights."""
        if self.train.collect_in_worker and self.algo.name != "sac":
            raise ValueError(
                "train.collect_in_worker needs algo.name: sac (PPO learns from its own rollouts)"
            )
        return self

    @model_validator(mode="after")
    def _training_scenario_has_a_share(self) -> ExperimentConfig:
        """A training scenario is named together with a share above 0, and only on the embedded simulator."""
        env = self.env
        if (env.training_scenario is None) != (env.training_scenario_share == 0.0):
            raise ValueError(
                "env.training_scenario and env.training_scenario_share go together: name a preset and give "
                "a share above 0, or neither"
            )
        if env.training_scenario is not None and env.world != "sim":
            raise ValueError("env.training_scenario runs on the embedded simulator only (env.world: sim)")
        return self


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
    message = first["msg"].removeprefix("Value error, ")
    if not first["loc"]:
        return message  # a check across sections: its message names the keys
    key = ".".join(str(part) for part in first["loc"])
    if first["type"] == "extra_forbidden":
        return f"unknown key {key!r}: remove it or check its spelling"
    got = first.get("input")
    shown = repr(got) if not isinstance(got, dict) else "a mapping"
    return f"key {key!r}: {message.lower()} (got {shown})"


def dump_config(config: ExperimentConfig) -> str:
    """The fully resolved config as YAML (saved in every run folder)."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
