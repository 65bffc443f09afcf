"""The autopilot on Town02's 10 evaluation routes: success >= 0.9 in empty traffic, >= 0.8 in regular traffic."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_map_path

from vlmrl.envs.autopilot import Autopilot
from vlmrl.worlds import make_env


def eval_success_rate(traffic: str, seed: int = 0) -> tuple[float, list[str]]:
    env = make_env(str(shared_map_path("Town02")), traffic, eval_mode=True, seed=seed)
    autopilot = Autopilot()
    successes, endings = [], []
    for route in range(10):
        env.reset(options={"route_index": route})
        while True:
            _, _, terminated, truncated, info = env.step(autopilot(env))
            if terminated or truncated:
                break
        successes.append(bool(info["state"].success))
        endings.append(info["termination"])
    return float(np.mean(successes)), endings


def test_autopilot_finishes_the_eval_routes_in_empty_traffic():
    rate, endings = eval_success_rate("empty")
    assert rate >= 0.9, endings


@pytest.mark.slow
def test_autopilot_finishes_the_eval_routes_in_regular_traffic():
    rate, endings = eval_success_rate("regular")
    assert rate >= 0.8, endings
