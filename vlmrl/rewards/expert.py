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

    min_speed_kmh: float = Field(20.0, gt=0)
    target_speed_kmh: float = Field(25.0, gt=0)
    max_speed_kmh: float = Field(35.0, gt=0)
    max_lateral_offset_m: float = Field(3.0, gt=0)
    max_heading_error_rad: float = Field(math.pi / 2, gt=0)
    max_lateral_offset_std_m: float = Field(0.4, gt=0)
    terminal_penalty: float = -10.0


@register
class ReferenceExpert(ExpertReward):
    name = "reward_fn5"
    paper_name = "reward_fn5"
    description = "the reference's expert reward: speed band 20-25-35 km/h times centre/heading/stability; -10 on failure"
    Params = ReferenceExpertParams
    params: ReferenceExpertParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        p = self.params
        shaped = (
            factors.band_speed_term(state.speed_kmh, p.min_speed_kmh, p.target_speed_kmh, p.max_speed_kmh)
            * factors.centering_factor(state.lateral_offset_m, p.max_lateral_offset_m)
            * factors.angle_factor(state.heading_error_rad, p.max_heading_error_rad)
            * factors.stability_factor(state.lateral_offset_std_m, p.max_lateral_offset_std_m)
        )
        return np.where(factors.failed(state), p.terminal_penalty, shaped)


class TirlParams(RewardParams):
    collision_reward: float = -1.0


@register
class Tirl(ExpertReward):
    name = "tirl"
    paper_name = "TIRL"
    description = "binary: -1 on a collision step, 0 otherwise (Cao et al. 2022)"
    Params = TirlParams
    params: TirlParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        return np.where(np.atleast_1d(state.collided), self.params.collision_reward, 0.0)


class WeightedSumParams(RewardParams):
    """gym-carla style sum: w_col*r_col + v_lon + 10*r_fast + r_out - 5*steer^2 + 0.2*r_lat + constant."""

    collision_weight: float
    max_speed_ms: float = Field(gt=0, description="r_fast = -1 above this longitudinal speed")
    out_of_lane_m: float = Field(
        4.0, gt=0, description="r_out = -1 beyond this offset (or on an OFF_ROUTE end)"
    )
    steer_weight: float = 5.0
    lateral_weight: float = 0.2
    constant: float


class ChenParams(WeightedSumParams):
    collision_weight: float = 200.0
    max_speed_ms: float = Field(8.0, gt=0)
    constant: float = -0.1


class ChatSceneParams(WeightedSumParams):
    collision_weight: float = 1.0
    max_speed_ms: float = Field(5.5, gt=0)
    constant: float = 0.1


class WeightedSumReward(ExpertReward):
    """r_col = -1 on collision, r_fast = -1 when too fast, r_out = -1 off lane, r_lat = -|steer| v_lon^2."""

    params: WeightedSumParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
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
    name = "chen"
    paper_name = "Chen"
    description = (
        "200*r_col + v_lon + 10*r_fast + r_out - 5*steer^2 - 0.2*|steer|*v_lon^2 - 0.1 (Chen et al. 2022)"
    )
    Params = ChenParams


@register
class ChatScene(WeightedSumReward):
    name = "chatscene"
    paper_name = "ChatScene"
    description = (
        "r_col + v_lon + 10*r_fast + r_out - 5*steer^2 - 0.2*|steer|*v_lon^2 + 0.1 (Zhang et al. 2024)"
    )
    Params = ChatSceneParams


class AsapParams(RewardParams):
    progress_per_m: float = 0.1
    success_reward: float = 1.0
    collision_reward: float = -5.0


@register
class Asap(ExpertReward):
    name = "asap"
    paper_name = "ASAP-RL"
    description = (
        "progress (0.1 per metre driven this step) + 1 on success - 5 on collision (Wang et al. 2023)"
    )
    Params = AsapParams
    params: AsapParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        p = self.params
        return (
            p.progress_per_m * np.asarray(state.distance_step_m, dtype=np.float64)
            + p.success_reward * np.atleast_1d(state.success)
            + p.collision_reward * np.atleast_1d(state.collided)
        )


class RevolveParams(RewardParams):
    target_speed_ms: float = 5.0
    min_speed_ms: float = Field(1.5, description="below it the car counts as inactive")
    collision_reward: float = -100.0
    inactivity_reward: float = -10.0


@register
class Revolve(ExpertReward):
    name = "revolve"
    paper_name = "Revolve"
    description = (
        "Revolve's best human-feedback reward: speed, centre and steer-smoothness terms, clipped to [-1, 1]"
    )
    Params = RevolveParams
    params: RevolveParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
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
    target_speed_ms: float = 5.0
    min_speed_ms: float = 1.5
    front_distance_scale_m: float = Field(20.0, gt=0)


@register
class RevolveAuto(ExpertReward):
    name = "revolve_auto"
    paper_name = "Revolve-auto"
    description = "Revolve's automatic-feedback reward: centre, speed, smoothness, free distance ahead; -1 if crashed/slow"
    Params = RevolveAutoParams
    params: RevolveAutoParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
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
