"""Every reward method against hand-computed values: synthesis (Eq. 11-12), terminal steps, expert rewards."""

import math

import numpy as np
import pytest

from vlmrl.core.state import DrivingState, Termination
from vlmrl.rewards import create_reward_method


def state(n: int = 1, **fields) -> DrivingState:
    """A batch of n states, zero except the given fields (scalars are broadcast)."""
    s = DrivingState.zeros(n)
    for name, value in fields.items():
        getattr(s, name)[:] = value
    return s


def reward(name: str, score, s: DrivingState, **params) -> np.ndarray:
    return create_reward_method(name, params).reward(None if score is None else np.asarray(score, float), s)


# --- VLM-RL: normalised CLG -> target speed -> r_speed * f_center * f_angle * f_stability ---


def test_synthesis_hand_value():
    # clg -0.0075 -> r'=0.5 -> v_target 12.5 km/h; v 10 -> r_speed 0.9; each factor 0.75.
    s = state(speed_kmh=10.0, lateral_offset_m=0.75, heading_error_rad=math.pi / 8, lateral_offset_std_m=0.1)
    assert reward("vlm_rl", [-0.0075], s)[0] == pytest.approx(0.9 * 0.75**3)


def test_synthesis_at_zero_speed_rewards_stopping_only_when_the_scene_is_unsafe():
    s = state(2, speed_kmh=0.0)
    np.testing.assert_allclose(reward("vlm_rl", [0.0, -0.015], s), [0.0, 1.0])


def test_synthesis_clips_the_score_beyond_the_thresholds():
    s = state(4, speed_kmh=25.0)
    np.testing.assert_allclose(reward("vlm_rl", [0.2, 0.0, -0.015, -0.5], s), [1.0, 1.0, 0.0, 0.0])


def test_synthesis_speed_term_goes_negative_above_v_target_plus_v_max_as_the_reference():
    s = state(speed_kmh=60.0)
    assert reward("vlm_rl", [-1.0], s)[0] == pytest.approx(1 - 60 / 25)


def test_factors_reach_zero_at_their_limits():
    on_limit = [
        {"lateral_offset_m": -3.0},
        {"heading_error_rad": -math.pi / 2},
        {"lateral_offset_std_m": 0.4},
        {"lateral_offset_m": 5.0},
    ]
    for fields in on_limit:
        assert reward("vlm_rl", [0.0], state(speed_kmh=25.0, **fields))[0] == 0.0


def test_angle_factor_uses_the_vehicle_heading_even_when_standing():
    # The reference's velocity-based angle made a standing car perfectly aligned (bug 6).
    s = state(speed_kmh=0.0, heading_error_rad=math.pi / 4)
    assert reward("vlm_rl", [-1.0], s)[0] == pytest.approx(0.5)


def test_terminal_steps_failure_gets_the_penalty_success_and_time_limit_do_not():
    kinds = [Termination.COLLISION, Termination.OFF_ROUTE, Termination.STALLED, Termination.TOO_FAST]
    kinds += [Termination.ROUTE_END, Termination.DISTANCE, Termination.TIME_LIMIT, Termination.NONE]
    s = state(len(kinds), speed_kmh=25.0, termination=np.array(kinds), terminal=np.array(kinds) != 0)
    s.success[:] = np.isin(s.termination, [Termination.ROUTE_END, Termination.DISTANCE])
    np.testing.assert_allclose(reward("vlm_rl", np.zeros(len(kinds)), s), [-10.0] * 4 + [1.0] * 4)
    bonus = reward("vlm_rl", np.zeros(len(kinds)), s, success_reward=2.0, rho=0.5)
    np.testing.assert_allclose(bonus, [-10.0] * 4 + [2.5, 2.5, 0.5, 0.5])


def test_single_goal_ablations_score_with_one_prompt():
    rng = np.random.default_rng(0)
    emb = rng.normal(size=(3, 8))
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    goal = emb[0]
    pos_only, neg_only = create_reward_method("vlm_rl_pos"), create_reward_method("vlm_rl_neg")
    assert list(pos_only.prompts()) == ["positive"] and list(neg_only.prompts()) == ["negative"]
    np.testing.assert_allclose(pos_only.score(emb, {"positive": goal}), emb @ goal)
    np.testing.assert_allclose(neg_only.score(emb, {"negative": goal}), -(emb @ goal))
    assert list(create_reward_method("vlm_rl").prompts()) == ["positive", "negative"]


# --- VLM baselines ---


def test_lord_and_lord_speed():
    s = state(2, speed_kmh=[10.0, 20.0])
    np.testing.assert_allclose(reward("lord", [0.7, 0.9], s), [0.7, 0.9])
    np.testing.assert_allclose(reward("lord_speed", [0.7, 0.9], s), [1.2, 1.9])


def test_vlm_sr_thresholds_at_032():
    np.testing.assert_allclose(reward("vlm_sr", [0.33, 0.32, 0.1], state(3)), [1.0, -1.0, -1.0])


def test_baselines_keep_the_reference_no_penalty_default_and_can_add_one():
    s = state(termination=Termination.COLLISION, terminal=True, collided=True)
    assert reward("roboclip", [0.25], s)[0] == pytest.approx(0.25)
    assert reward("vlm_rm", [0.9], s, terminal_penalty=-10.0)[0] == -10.0


# --- expert rewards ---


@pytest.mark.parametrize(
    ("speed", "expected"), [(0, 0.0), (10, 0.5), (22, 1.0), (25, 1.0), (30, 0.5), (35, 0.0)]
)
def test_reward_fn5_speed_band(speed, expected):
    assert reward("reward_fn5", None, state(speed_kmh=speed))[0] == pytest.approx(expected)


def test_reward_fn5_factors_and_terminal_penalty():
    stalled = [Termination.NONE, Termination.STALLED]
    s = state(2, speed_kmh=22.0, lateral_offset_m=1.5, termination=stalled, terminal=[False, True])
    np.testing.assert_allclose(reward("reward_fn5", None, s), [0.5, -10.0])
    cut_short = state(2, speed_kmh=22.0, lateral_offset_m=1.5, termination=stalled, terminal=[False, False])
    np.testing.assert_allclose(reward("reward_fn5", None, cut_short), [0.5, 0.5])  # a truncated stall


def test_tirl_collision_penalty_fires_on_the_terminal_collision_step():
    s = state(2, collided=[False, True], terminal=[False, True], termination=[0, Termination.COLLISION])
    np.testing.assert_allclose(reward("tirl", None, s), [0.0, -1.0])


def test_chen_hand_values():
    base = {"longitudinal_speed_ms": 5.0, "steer": 0.2}
    assert reward("chen", None, state(**base))[0] == pytest.approx(5 - 5 * 0.04 - 0.2 * 0.2 * 25 - 0.1)
    crashed = reward("chen", None, state(**base, collided=True, terminal=True))[0]
    assert crashed == pytest.approx(3.7 - 200)
    fast = state(longitudinal_speed_ms=9.0)
    assert reward("chen", None, fast)[0] == pytest.approx(9 - 10 - 0.1)
    assert reward("chen", None, state(lateral_offset_m=-4.5))[0] == pytest.approx(-1 - 0.1)
    # The env may end the episode off-route before 4 m (3 m by default): r_out still fires then.
    off_route = state(lateral_offset_m=3.1, terminal=True, termination=Termination.OFF_ROUTE)
    assert reward("chen", None, off_route)[0] == pytest.approx(-1 - 0.1)


def test_chatscene_hand_values_include_the_constant_bonus():
    assert reward("chatscene", None, state(longitudinal_speed_ms=5.0, steer=0.2))[0] == pytest.approx(3.9)
    assert reward("chatscene", None, state(longitudinal_speed_ms=6.0))[0] == pytest.approx(6 - 10 + 0.1)
    assert reward("chatscene", None, state(collided=True))[0] == pytest.approx(-1 + 0.1)


def test_asap_progress_is_per_step_not_cumulative():
    s = state(3, distance_step_m=1.5, distance_driven_m=[0.0, 1000.0, 1000.0], success=[False, False, True])
    np.testing.assert_allclose(reward("asap", None, s), [0.15, 0.15, 1.15])
    assert reward("asap", None, state(collided=True))[0] == -5.0


def test_revolve_hand_values():
    cruising = state(speed_kmh=5 * 3.6)
    assert reward("revolve", None, cruising)[0] == 1.0  # 2*sigmoid(2) + 1 + 0.5, clipped
    slow_lane = state(speed_kmh=3 * 3.6, lateral_offset_m=0.2, steer_std_episode=0.1)
    expected = 2 / (1 + math.exp(2)) + math.exp(-2) + 0.5 * math.exp(-1)
    assert reward("revolve", None, slow_lane)[0] == pytest.approx(expected)
    assert reward("revolve", None, state(speed_kmh=1.0))[0] == -1.0
    assert reward("revolve", None, state(speed_kmh=18.0, collided=True))[0] == -1.0


def test_revolve_auto_hand_values():
    s = state(speed_kmh=3 * 3.6, lateral_offset_m=0.5, steer_std_episode=0.2, front_distance_m=4.0)
    expected = math.exp(-2) + math.exp(-1) + math.exp(-2) + 0.2
    assert reward("revolve_auto", None, s)[0] == pytest.approx(expected)
    assert reward("revolve_auto", None, state(speed_kmh=18.0, front_distance_m=20.0))[0] == 1.0
    assert reward("revolve_auto", None, state(speed_kmh=18.0, collided=True))[0] == -1.0


def test_every_method_is_vectorised_and_keeps_the_batch_shape():
    from vlmrl.rewards import REGISTRY

    rng = np.random.default_rng(1)
    n = 7
    emb = rng.normal(size=(n, 12))
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    s = state(n, speed_kmh=rng.uniform(0, 40, n), lateral_offset_m=rng.normal(0, 1, n))
    for name in REGISTRY:
        method = create_reward_method(name)
        text = {role: emb[i] for i, role in enumerate(method.prompts())}
        score = method.score(emb, text)
        assert (score is None) == (not method.needs_vlm), name
        out = method.reward(score, s)
        assert out.shape == (n,) and np.all(np.isfinite(out)), name
        single = method.reward(
            None if score is None else score[:1],
            DrivingState.stack([state(speed_kmh=s.speed_kmh[0], lateral_offset_m=s.lateral_offset_m[0])]),
        )
        assert single[0] == pytest.approx(out[0]), name
