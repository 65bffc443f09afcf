"""Hardware profiles: `gpu` keeps a method's file as written (the paper's settings); `cpu` sizes the
update work, how long a training episode may stand still and where SAC collects, for two CPU cores and a
budget of minutes, without changing the method (reward, observation, network, algorithm) or the evaluation.

The CPU profile's values were chosen by measuring env steps per second and learning per wall-clock
minute on 2 cores (docs/results/README.md). The changes are recorded in the run's saved config under
`profile.changes`.
"""

from __future__ import annotations

from typing import Any

from vlmrl.config import ExperimentConfig
from vlmrl.core.errors import UserError
from vlmrl.core.machine import usable_cpus

PROFILES = ("cpu", "gpu")

CPU_CHANGES: dict[str, dict[str, Any]] = {
    "sac": {
        "algo.sac.batch_size": 64,
        # One BEV encoder per gradient step instead of SB3's three (vlmrl.rl.shared_encoder): 53 ms per
        # update against 119 ms, so twice the updates fit in the same time. Measured side by side for 40
        # minutes (`vlmrl bench learn`, docs/results): validation SR 0.7 vs 0.0 at 30 minutes; on the
        # test routes SR 0.6 vs 0.5, collision rate 0.33 vs 0.50.
        "algo.sac.shared_encoder": True,
        "algo.sac.gradient_steps": 12,
        # 3-step returns carry the collision penalty and the speed reward back 3x faster per update, at
        # no cost per update. Side by side for 19 CPU-minutes each (`vlmrl bench learn`, docs/results, one
        # seed): test SR 0.93 vs 0.13, collision rate 0.07 vs 0.17.
        "algo.sac.n_steps": 3,
        "algo.sac.learning_starts": 2_000,
        # With 5-10x fewer gradient steps per env step than the paper, SAC's learned temperature would take
        # 5-10x more env steps to fall from SB3's initial 1.0 (measured with 6 per 64: 0.99 -> 0.89 over 15k
        # steps at lr 1e-4, the policy staying near-random); it is still learned towards the same target.
        "algo.sac.ent_coef": "auto_0.1",
        # A training episode that stands still ends after 30 s instead of the paper's 90 s (validation and
        # evaluation keep 90 s): 23-31 % of VLM-RL's env steps in 25-minute runs were the last 90 s of
        # stalled episodes. 30 s is above the longest stop of the autopilot in 800 s of grid_small's regular
        # traffic (27.9 s; on Town02, 1 of its 146 stops in 4 x 800 s was longer, 44.5 s). Three VLM-RL
        # seeds, 25 CPU-minutes each (docs/results): test SR 0.80 / 0.00 / 0.77 -> 0.93 / 0.10 / 0.90,
        # collision rate 0.20 / 0.00 / 0.23 -> 0.07 / 0.07 / 0.10.
        "env.stall_time_s": 30.0,
    },
    "ppo": {},
}

# Only on CPUs with native bf16 matrix instructions (AVX512-BF16 or AMX): on such a CPU the BEV CNN's
# batch-64 forward, backward and Adam step took 25 ms under bf16 autocast against 30 ms in fp32; on an
# AVX2-only CPU (AMD EPYC), where bf16 is emulated, one SB3 SAC gradient step took 5,844 ms against 427 ms.
NATIVE_BF16_CHANGES: dict[str, Any] = {"algo.autocast_bf16": True}

# Only for SAC in the embedded simulator on two or more usable cores: SB3's collect-then-train loop leaves
# the second core idle, and the envs and a copy of the actor in a worker process (vlmrl.rl.collector)
# collect the next round while SAC trains. 29 % more env steps and updates per wall-clock minute at the same
# CPU per step. Three grid_small seeds of 30 wall-clock minutes with it drove test SR 0.93 / 1.00 / 0.93
# (docs/results, "Three seeds with the collection worker"). A run pinned to one core (`bench learn --vs`)
# has no second core to give, and the worker has not yet run against a CARLA server.
MULTI_CORE_SAC_CHANGES: dict[str, Any] = {"train.collect_in_worker": True}


def default_profile() -> str:
    """`gpu` when CUDA is available, else `cpu`."""
    import torch

    return "gpu" if torch.cuda.is_available() else "cpu"


def profile_changes(profile: str, algo_name: str, world: str = "sim") -> dict[str, Any]:
    """The dotted-key overrides a profile applies to a config of algorithm `algo_name` in `world` on this
    machine, as far as this process may use it."""
    if profile not in PROFILES:
        raise UserError(f"unknown profile {profile!r}: use one of {', '.join(PROFILES)}")
    if profile == "gpu":
        return {}
    from vlmrl.vlm.torch_encoder import cpu_supports_bf16

    changes = {**(NATIVE_BF16_CHANGES if cpu_supports_bf16() else {}), **CPU_CHANGES[algo_name]}
    if algo_name == "sac" and world == "sim" and usable_cpus() >= 2:
        changes |= MULTI_CORE_SAC_CHANGES
    return changes


def refit_to_this_machine(config: ExperimentConfig) -> str | None:
    """A resumed run keeps its saved config, except bf16 that the cpu profile chose on a CPU with native
    bf16: on one without it (no CUDA either) the run goes on in fp32. A note saying so, or None."""
    from vlmrl.vlm.torch_encoder import cpu_supports_bf16

    key = next(iter(NATIVE_BF16_CHANGES))
    chosen_by_profile = config.profile.name == "cpu" and key in config.profile.changes
    if not chosen_by_profile or default_profile() == "gpu" or cpu_supports_bf16():
        return None
    config.algo.autocast_bf16 = False
    del config.profile.changes[key]
    return (
        "this CPU has no native bf16 (the run started on one that had it): the cpu profile resumes it in fp32"
    )
