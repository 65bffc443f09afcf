"""Hand-written rewards of the paper's baselines, as each source paper intends them (docs/rewards.md).

Unlike the reference, a collision or out-of-lane step is scored by the function itself (the reference
returns 0 on every terminal step of these baselines, so TIRL was identically zero).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from vlmrl.core.state import DrivingState, Termination
from vlmrl.rewards import factors
from vlmrl.rewards.base import RewardMethod, RewardParams, register


class ExpertReward(RewardMethod):
    """A reward of the vehicle state alone."""

    needs_vlm = False


class ReferenceExpertParams(RewardParams):
    """reward_fn5 (`reward_fn_5_default`): speed band in km/h, factor limits, terminal penalty."""

    min_speed_kmh: float = Field(default=20.0, gt=0)
    target_speed_kmh: float = Field(default=25.0, gt=0)
    max_speed_kmh: float = Field(default=35.0, gt=0)
    max_lateral_offset_m: float = Field(default=3.0, gt=0)
    max_heading_error_rad: float = Field(default=math.pi / 2, gt=0)
    max_lateral_offset_std_m: float = Field(default=0.4, gt=0)
    terminal_penalty: float = -10.0


@register
class ReferenceExpert(ExpertReward):
    """The reference's `reward_fn5`: VLM-RL's synthesis (Eq. 11) with a fixed speed band, no CLG."""

    name = "reward_fn5"
    paper_name = "reward_fn5"
    description = (
        "the reference's expert reward: speed band (min/target/max_speed_kmh) times centre/heading/stability; "
        "terminal_penalty on failure"
    )
    Params = ReferenceExpertParams
    params: ReferenceExpertParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        """r = speed_band(v) * f_center * f_angle * f_stability (Eq. 11 factors); terminal_penalty on failure.

        speed_band, v in km/h: v/min_speed_kmh below that, 1 up to target_speed_kmh, 0 at max_speed_kmh.
        """
        p = self.params
        shaped = (
            factors.band_speed_term(state.speed_kmh, p.min_speed_kmh, p.target_speed_kmh, p.max_speed_kmh)
            * factors.centering_factor(state.lateral_offset_m, p.max_lateral_offset_m)
            * factors.angle_factor(state.heading_error_rad, p.max_heading_error_rad)
            * factors.stability_factor(state.lateral_offset_std_m, p.max_lateral_offset_std_m)
        )
        return np.where(factors.failed(state), p.terminal_penalty, shaped)


class TirlParams(RewardParams):
    """TIRL: collision_reward, the reward of a collision step (every other step earns 0)."""

    collision_reward: float = -1.0


@register
class Tirl(ExpertReward):
    """TIRL (Cao et al. 2022): a sparse collision penalty and nothing else."""

    name = "tirl"
    paper_name = "TIRL"
    description = "binary: collision_reward on a collision step, 0 otherwise (Cao et al. 2022)"
    Params = TirlParams
    params: TirlParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        """r = collision_reward on a collision step, else 0 (the reference's wrapper zeroed it)."""
        return np.where(np.atleast_1d(state.collided), self.params.collision_reward, 0.0)


class WeightedSumParams(RewardParams):
    """The weights (collision_weight, steer_weight, lateral_weight, constant) and limits of the weighted sum.

    max_speed_ms is where r_fast fires, out_of_lane_m where r_out does; each paper's subclass sets its values.
    """

    collision_weight: float
    max_speed_ms: float = Field(gt=0, description="r_fast = -1 above this longitudinal speed")
    out_of_lane_m: float = Field(
        default=4.0, gt=0, description="r_out = -1 beyond this offset (or on an OFF_ROUTE end)"
    )
    steer_weight: float = 5.0
    lateral_weight: float = 0.2
    constant: float


class ChenParams(WeightedSumParams):
    """Chen et al.'s values (the reference's): heavy collision_weight, their max_speed_ms, a step cost."""

    collision_weight: float = 200.0
    max_speed_ms: float = Field(default=8.0, gt=0)
    constant: float = -0.1


class ChatSceneParams(WeightedSumParams):
    """ChatScene's values (the reference's): unit collision_weight, a lower max_speed_ms, a step bonus."""

    collision_weight: float = 1.0
    max_speed_ms: float = Field(default=5.5, gt=0)
    constant: float = 0.1


class WeightedSumReward(ExpertReward):
    """r_col = -1 on collision, r_fast = -1 when too fast, r_out = -1 off lane, r_lat = -|steer| v_lon^2."""

    params: WeightedSumParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        """r = w_col*r_col + v_lon + 10*r_fast + r_out - w_steer*steer^2 + w_lat*r_lat + constant.

        w_col, w_steer, w_lat = collision_weight, steer_weight, lateral_weight; v_lon in m/s. r_out also
        fires on an OFF_ROUTE end, which may come before out_of_lane_m.
        """
        p = self.params
        v_lon = np.asarray(state.longitudinal_speed_ms, dtype=np.float64)
        steer = np.asarray(state.steer, dtype=np.float64)
        r_col = -np.atleast_1d(state.collided).astype(np.float64)
        r_fast = -(v_lon > p.max_speed_ms).astype(np.float64)
        off_lane = (np.abs(state.lateral_offset_m) > p.out_of_lane_m) | (
            state.termination == Termination.OFF_ROUTE
        )
        r_out = -off_lane.astype(np.float64)
        r_lat = -np.abs(steer) * v_lon**2
        return (
            p.collision_weight * r_col
            + v_lon
            + 10.0 * r_fast
            + r_out
            - p.steer_weight * steer**2
            + p.lateral_weight * r_lat
            + p.constant
        )


@register
class Chen(WeightedSumReward):
    """Chen et al. 2022's weighted-sum expert reward (the reference's `reward_fn_Chen`)."""

    name = "chen"
    paper_name = "Chen"
    description = (
        "collision_weight*r_col + v_lon + 10*r_fast + r_out - steer_weight*steer^2 "
        "- lateral_weight*|steer|*v_lon^2 + constant (Chen et al. 2022)"
    )
    Params = ChenParams


@register
class ChatScene(WeightedSumReward):
    """ChatScene's (Zhang et al. 2024) weighted-sum expert reward (the reference's `reward_fn_chatscene`)."""

    name = "chatscene"
    paper_name = "ChatScene"
    description = "chen's weighted sum with ChatScene's weights, speed limit and constant (Zhang et al. 2024)"
    Params = ChatSceneParams


class AsapParams(RewardParams):
    """ASAP-RL: progress_per_m (reward per metre driven), success_reward and collision_reward."""

    progress_per_m: float = 0.1
    success_reward: float = 1.0
    collision_reward: float = -5.0


@register
class Asap(ExpertReward):
    """ASAP-RL (Wang et al. 2023): progress, success and collision terms (the overtaking term is a stub)."""

    name = "asap"
    paper_name = "ASAP-RL"
    description = (
        "progress_per_m * metres driven this step + success_reward on success + collision_reward on a "
        "collision (Wang et al. 2023)"
    )
    Params = AsapParams
    params: AsapParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        """r = progress_per_m * metres this step + success_reward * success + collision_reward * collided.

        Progress is per step, not the reference's cumulative distance (which grows without bound).
        """
        p = self.params
        return (
            p.progress_per_m * np.asarray(state.distance_step_m, dtype=np.float64)
            + p.success_reward * np.atleast_1d(state.success)
            + p.collision_reward * np.atleast_1d(state.collided)
        )


class RevolveParams(RewardParams):
    """Revolve: target_speed_ms of the speed score, min_speed_ms (inactive below), the two penalties."""

    target_speed_ms: float = 5.0
    min_speed_ms: float = Field(default=1.5, description="below it the car counts as inactive")
    collision_reward: float = -100.0
    inactivity_reward: float = -10.0


@register
class Revolve(ExpertReward):
    """Revolve (Hazra et al. 2024): the best reward its LLM evolutionary search found with human feedback."""

    name = "revolve"
    paper_name = "Revolve"
    description = (
        "Revolve's best human-feedback reward: speed, centre and steer-smoothness terms (inactivity_reward "
        "below min_speed_ms, collision_reward on a collision), clipped to [-1, 1]"
    )
    Params = RevolveParams
    params: RevolveParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        """r = clip(2*sigmoid(k/0.5) + exp(-|d|/0.1) + 0.5*exp(-std(steer)/0.1), -1, 1), v in m/s.

        d = lateral offset, k = 1 - |v - target_speed_ms|/1.75 within 1 m/s of target_speed_ms, else -1;
        the sum is inactivity_reward below min_speed_ms and collision_reward on a collision (before the clip).
        """
        p = self.params
        s = factors.speed_ms(state)
        speed_score = np.where(
            np.abs(s - p.target_speed_ms) <= 1.0, 1.0 - np.abs(s - p.target_speed_ms) / 1.75, -1.0
        )
        speed_term = 2.0 / (1.0 + np.exp(-speed_score / 0.5))
        position_term = np.exp(-np.abs(state.lateral_offset_m) / 0.1)
        smoothness_term = 0.5 * np.exp(-np.asarray(state.steer_std_episode) / 0.1)
        total = speed_term + position_term + smoothness_term
        total = np.where(s < p.min_speed_ms, p.inactivity_reward, total)
        total = np.where(np.atleast_1d(state.collided), p.collision_reward, total)
        return np.clip(total, -1.0, 1.0)


class RevolveAutoParams(RewardParams):
    """Revolve-auto: target_speed_ms, min_speed_ms (r = -1 below it), front_distance_scale_m (gap worth 1)."""

    target_speed_ms: float = 5.0
    min_speed_ms: float = 1.5
    front_distance_scale_m: float = Field(default=20.0, gt=0)


@register
class RevolveAuto(ExpertReward):
    """Revolve-auto: the reward Revolve's search found with automatic (Eureka-style) feedback, not human."""

    name = "revolve_auto"
    paper_name = "Revolve-auto"
    description = (
        "Revolve's automatic-feedback reward: centre, speed, smoothness, free distance ahead; -1 if crashed "
        "or below min_speed_ms"
    )
    Params = RevolveAutoParams
    params: RevolveAutoParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        """r = clip(exp(-2|d|) + exp(-|v - v_t|) + exp(-std(steer)/0.1) + clip(gap/scale, 0, 1), -1, 1).

        v in m/s, v_t = target_speed_ms, gap = free distance ahead, scale = front_distance_scale_m;
        -1 if collided or v < min_speed_ms.
        """
        p = self.params
        s = factors.speed_ms(state)
        total = (
            np.exp(-2.0 * np.abs(state.lateral_offset_m))
            + np.exp(-np.abs(s - p.target_speed_ms))
            + np.exp(-np.asarray(state.steer_std_episode) / 0.1)
            + np.clip(np.asarray(state.front_distance_m) / p.front_distance_scale_m, 0.0, 1.0)
        )
        total = np.where(np.atleast_1d(state.collided) | (s < p.min_speed_ms), -1.0, total)
        return np.clip(total, -1.0, 1.0)
