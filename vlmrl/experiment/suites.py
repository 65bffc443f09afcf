"""The paper's studies as data: each suite is a named list of (row, config, overrides) plus how to evaluate.

`SUITES` is the only place a study is defined; `vlmrl.experiment.plan` expands a suite into its grid of
runs (each entry x seed) without knowing any suite by name. A row the code base cannot express yet has
`missing` set: it is listed (dry-run, suite.json) and never run.

Map values that are paths (`../shared/maps/carla/Town02.xodr`) are looked up relative to the working
directory, then to the repository's root; `TRAIN_MAP` in `eval_maps` stands for the run's own `env.map`.
"""

from __future__ import annotations

from dataclasses import dataclass

from vlmrl.core.vocabulary import TRAFFIC_DENSITIES

TRAIN_MAP = "@train"  # in eval_maps: the map the run was trained on (its env.map)
CARLA_MAPS = "../shared/maps/carla"  # CARLA's own towns (not shipped with vlmrl)
TOWN01 = f"{CARLA_MAPS}/Town01.xodr"
TOWN02 = f"{CARLA_MAPS}/Town02.xodr"

MISSING_BEV_CAMERA = (
    "the config cannot choose the policy's observation: vlmrl/config.py has no env.observation key and "
    "DrivingEnv always observes its own BEV masks; the RGB frame (vlmrl/render/frame.py) goes to the VLM only, "
    "and there is no CARLA segmentation-camera BEV to swap in"
)

# Settings that make a run a few seconds long: for the hidden `_smoke` suite the tests run.
SMOKE_OVERRIDES = (
    "algo.sac.learning_starts=100",
    "algo.sac.train_freq=16",
    "algo.sac.gradient_steps=2",
    "algo.sac.batch_size=16",
    "algo.sac.buffer_size=3000",
    "algo.net_arch=[32,32]",
    "train.checkpoint_every=150",
    "train.log_every=50",
    "train.labeller_queue=64",
    "train.validate_every=0",
)


@dataclass(frozen=True)
class Entry:
    """One row of a study: the paper's name for it, the shipped config and the overrides on top."""

    paper: str
    config: str
    overrides: tuple[str, ...] = ()
    variant: str = ""  # appended to the run name (`vlm_rl-town02-s100`)
    missing: str = ""  # why this row cannot run here; listed, never run

    @property
    def stem(self) -> str:
        """The run-folder name stem: config, plus the variant if any."""
        return f"{self.config}-{self.variant}" if self.variant else self.config


@dataclass(frozen=True)
class Suite:
    """A study: its rows and the evaluation of every run's best (else last) checkpoint."""

    reproduces: str
    entries: tuple[Entry, ...]
    eval_maps: tuple[str, ...] = (TRAIN_MAP,)
    eval_traffic: tuple[str, ...] = ("regular",)
    eval_seeds: tuple[int, ...] = (0,)
    eval_routes: tuple[int, ...] | None = None  # test-route indices (default: all 10)
    eval_max_steps: int | None = None
    hidden: bool = False


_EXPERT_AND_LM = (
    Entry("TIRL-SAC", "tirl_sac"),
    Entry("TIRL-PPO", "tirl_ppo"),
    Entry("Chen-SAC", "chen_sac"),
    Entry("ASAP-RL-PPO", "asap_ppo"),
    Entry("ChatScene-SAC", "chatscene_sac"),
    Entry("ChatScene-PPO", "chatscene_ppo"),
    Entry("Revolve", "revolve"),
    Entry("Revolve-auto", "revolve_auto"),
    Entry("VLM-SR", "vlm_sr"),
    Entry("RoboCLIP", "roboclip"),
    Entry("VLM-RM", "vlm_rm"),
    Entry("LORD", "lord"),
    Entry("LORD-Speed", "lord_speed"),
)
_TOWN02 = ("env.map=" + TOWN02,)

SUITES: dict[str, Suite] = {
    "main": Suite(
        "Tables 1-2: every method of the paper, trained and tested on the training town",
        (*_EXPERT_AND_LM, Entry("VLM-RL", "vlm_rl"), Entry("VLM-RL-PPO", "vlm_rl_ppo")),
    ),
    "ablation": Suite(
        "Table 3: the contrasting goal (CLG) against its positive-only and negative-only halves",
        (
            Entry("VLM-RL-bev", "vlm_rl", variant="bev", missing=MISSING_BEV_CAMERA),
            Entry("VLM-RL-neg", "vlm_rl_neg"),
            Entry("VLM-RL-pos", "vlm_rl_pos"),
            Entry("VLM-RL-full", "vlm_rl"),
        ),
    ),
    "clip-size": Suite(
        "Fig. 16: VLM-RL with OpenCLIP ViT-B-32, ViT-L-14, ViT-H-14 and ViT-bigG-14",
        (
            Entry("VLM-RL-B", "vlm_rl_clip_b32"),
            Entry("VLM-RL-L", "vlm_rl_clip_l14"),
            Entry("VLM-RL-H", "vlm_rl_clip_h14"),
            Entry("VLM-RL-bigG", "vlm_rl_clip_bigg"),
        ),
    ),
    "towns": Suite(
        "Table 4: trained on CARLA's Town02, tested on it and on unseen towns",
        (
            Entry("ChatScene-SAC", "chatscene_sac", _TOWN02, variant="town02"),
            Entry("Revolve", "revolve", _TOWN02, variant="town02"),
            Entry("VLM-RL", "vlm_rl", _TOWN02, variant="town02"),
        ),
        eval_maps=(TRAIN_MAP, TOWN01, "grid_small", "grid_large", "multilane"),
    ),
    "traffic": Suite(
        "Table 5: trained in regular traffic, tested in empty, regular and dense traffic",
        (
            Entry("ChatScene-SAC", "chatscene_sac"),
            Entry("Revolve", "revolve"),
            Entry("VLM-RL", "vlm_rl"),
        ),
        eval_traffic=tuple(TRAFFIC_DENSITIES),
    ),
    "ppo": Suite(
        "Fig. 17: VLM-RL-PPO against the PPO baselines",
        (
            Entry("VLM-RL-PPO", "vlm_rl_ppo"),
            Entry("TIRL-PPO", "tirl_ppo"),
            Entry("ASAP-RL-PPO", "asap_ppo"),
            Entry("ChatScene-PPO", "chatscene_ppo"),
        ),
    ),
    # Seconds-long runs for the tests (not listed): the machinery, not a result.
    "_smoke": Suite(
        "the tests' smoke suite: tiny Chen-SAC runs, one short test route",
        (Entry("Chen-SAC", "chen_sac", SMOKE_OVERRIDES),),
        eval_routes=(0,),
        eval_max_steps=30,
        hidden=True,
    ),
}


def public_suites() -> list[str]:
    """The suites a user picks from (hidden ones excluded), in table order."""
    return [name for name, suite in SUITES.items() if not suite.hidden]
