"""Same seeds, same episodes and rewards: a recorded trace of the autopilot and a random policy replayed.

The trace (tests/data/determinism.npz) was recorded before the architecture renovation; any refactor that
changes what the simulator, the env or the rewards compute shows up here as a mismatch. The VLM's scores
(and the VLM-RL reward) depend on the encoder's precision, bf16 on CPUs with native bf16 and fp32 elsewhere,
so they are kept once per precision (`KEY@bf16`, `KEY@fp32`) and compared within VLM_ATOL: the encoder's
kernels differ by CPU (AVX2, AVX-512, AMX), and so do its last bits. Re-record only for an intended change of
behaviour: `python tests/test_determinism.py --record` (it replaces this machine's precision's VLM arrays
and keeps the other's).
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np
import pytest

GOLDEN = Path(__file__).parent / "data" / "determinism.npz"
SHARED_TOWN02 = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "carla" / "Town02.xodr"
STEPS = 300
THETA_MIN, THETA_MAX = -0.25, 0.1  # the VLM-RL reward's window on the score
# The VLM score's tolerance per precision. Measured on an AMD EPYC (AVX-512 BF16) against the golden's
# machine: 1.3e-7 in fp32, 5.5e-4 in bf16 (under one bf16 step of 2^-10 at the scores' 0.24).
VLM_ATOL = {"fp32": 1e-6, "bf16": 2e-3}
CASES = [(town, policy) for town in ("grid_small", "Town02") for policy in ("autopilot", "random")]


def _map_source(town: str) -> str:
    return str(SHARED_TOWN02) if town == "Town02" else town


def record(town: str, policy: str) -> dict[str, np.ndarray]:
    """STEPS env steps on `town` with regular traffic, seed 7; ego, actors, observations and both rewards
    (the VLM's arrays named with the precision the encoder computed them in)."""
    import gymnasium
    import torch

    import vlmrl  # noqa: F401  (registers the env id)
    from vlmrl.envs.autopilot import Autopilot
    from vlmrl.rewards import create_reward_method
    from vlmrl.vlm import load_encoder

    env = gymnasium.make("vlmrl/Driving-v0", map=_map_source(town), traffic="regular", seed=7).unwrapped
    env.action_space.seed(7)
    pilot = Autopilot()
    encoder = load_encoder("vlmrl-sandbox", device="cpu")
    vlm_rl = create_reward_method("vlm_rl", {"theta_min": THETA_MIN, "theta_max": THETA_MAX})
    chen = create_reward_method("chen")
    obs, info = env.reset()
    ego, actors, digests, vectors, frames, states, ends = [], [], [], [], [], [], []
    for _ in range(STEPS):
        action = pilot(env) if policy == "autopilot" else env.action_space.sample()
        obs, _, terminated, truncated, info = env.step(action)
        snap = env.snapshot
        ego.append([*snap.ego_xy, snap.ego_yaw_rad, snap.ego_speed_ms])
        actors.append([np.sum(snap.actor_xy), np.sum(snap.actor_speed_ms), len(snap.actor_ids)])
        digests.append(hashlib.sha256(obs["bev"].tobytes()).digest()[:8])
        vectors.append(np.concatenate([obs["state"], obs["waypoints"].ravel()]))
        frames.append(env.vlm_frame().copy())
        states.append(info["state"])
        ends.append(terminated or truncated)
        if terminated or truncated:
            pilot = Autopilot()
            obs, info = env.reset()
    env.close()
    batch = type(states[0]).stack(states)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the encoder's sums in one order, whatever the machine's thread count
    try:
        score = vlm_rl.score(encoder.encode_images(np.stack(frames)), vlm_rl.embed_prompts(encoder))
    finally:
        torch.set_num_threads(threads)
    precision = "bf16" if encoder.image_precision == torch.bfloat16 else "fp32"
    return {
        "ego": np.asarray(ego),
        "actors": np.asarray(actors),
        "bev_sha": np.frombuffer(b"".join(digests), dtype=np.uint64),
        "obs_vectors": np.asarray(vectors),
        "ends": np.asarray(ends),
        f"vlm_rl_score@{precision}": score,
        f"vlm_rl_reward@{precision}": vlm_rl.reward(score, batch),
        "chen_reward": chen.reward(None, batch),
    }


def _atol(key: str) -> float:
    """1e-9 for the simulator's arrays; the VLM score within its precision's tolerance, and the VLM-RL
    reward within 1 / (THETA_MAX - THETA_MIN) times that (its slope in the score at most, with rho 1)."""
    name, _, precision = key.partition("@")
    if not precision:
        return 1e-9
    return VLM_ATOL[precision] / (THETA_MAX - THETA_MIN if name == "vlm_rl_reward" else 1.0)


@pytest.fixture(scope="module")
def golden() -> dict[str, np.ndarray]:
    return dict(np.load(GOLDEN))


@pytest.mark.parametrize(("town", "policy"), CASES)
def test_same_seed_same_episodes_and_rewards(golden, town: str, policy: str) -> None:
    if town == "Town02" and not SHARED_TOWN02.is_file():
        pytest.skip(f"{SHARED_TOWN02} not present (CARLA's towns are not shipped with vlmrl)")
    trace = record(town, policy)
    for key, value in trace.items():
        expected = golden[f"{town}/{policy}/{key}"]
        if value.dtype.kind in "fc":
            np.testing.assert_allclose(
                value, expected, rtol=0, atol=_atol(key), err_msg=f"{town}/{policy}/{key}"
            )
        else:
            np.testing.assert_array_equal(value, expected, err_msg=f"{town}/{policy}/{key}")


if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    arrays = dict(np.load(GOLDEN)) if GOLDEN.is_file() else {}
    arrays.update({f"{t}/{p}/{k}": v for t, p in CASES for k, v in record(t, p).items()})
    np.savez_compressed(GOLDEN, **arrays)
    print(f"wrote {GOLDEN} ({len(arrays)} arrays)")
