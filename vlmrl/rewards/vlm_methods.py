"""Rewards computed from a VLM: VLM-RL (CLG + hierarchical synthesis) and its ablations, and the VLM baselines.

Defaults reproduce the reference's behaviour (see docs/rewards.md for every constant and why).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from pydantic import Field, model_validator

from vlmrl.core.state import DrivingState
from vlmrl.core.vocabulary import NEGATIVE_GOAL, POSITIVE_GOAL
from vlmrl.rewards import factors, semantic
from vlmrl.rewards.base import RewardMethod, RewardParams, register


class SynthesisParams(RewardParams):
    """Hierarchical synthesis (Eq. 11) and the final reward (Eq. 12)."""

    v_max_kmh: float = Field(
        default=25.0, gt=0, description="v_max: target speed = r'_CLG * v_max (reference: 25 km/h)"
    )
    max_lateral_offset_m: float = Field(default=3.0, gt=0, description="f_center reaches 0 here")
    max_heading_error_rad: float = Field(default=math.pi / 2, gt=0, description="f_angle reaches 0 here")
    max_lateral_offset_std_m: float = Field(default=0.4, gt=0, description="f_stability reaches 0 here")
    rho: float = Field(default=1.0, gt=0, description="weight of r_synthesis in Eq. 12")
    success_reward: float = Field(
        default=0.0, description="r_task on a success step (the reference pays none)"
    )
    terminal_penalty: float = Field(
        default=-10.0, description="reward on a failure step, replacing the rest (reference)"
    )


class ClgParams(SynthesisParams):
    """CLG (Eq. 7) with normalisation thresholds (Eq. 10) on the alpha-weighted score."""

    positive_goal: str = POSITIVE_GOAL
    negative_goal: str = NEGATIVE_GOAL
    alpha: float = Field(default=0.5, ge=0, le=1, description="weight of the positive goal; beta = 1 - alpha")
    # -0.015 on 0.5*(pos - neg) is the reference's 0.03 on (neg - pos); the paper prints -0.03 (docs/rewards.md).
    theta_min: float = -0.015
    theta_max: float = 0.0

    @model_validator(mode="after")
    def _thresholds_ordered(self) -> ClgParams:
        if not self.theta_min < self.theta_max:
            raise ValueError(f"theta_min ({self.theta_min}) must be below theta_max ({self.theta_max})")
        return self


class PositiveOnlyParams(ClgParams):
    """VLM-RL-pos: alpha = 1, the score is sim(pos); thresholds must sit in the model's similarity range."""

    alpha: float = Field(default=1.0, ge=0, le=1)
    theta_min: float = 0.20
    theta_max: float = 0.23


class NegativeOnlyParams(ClgParams):
    """VLM-RL-neg: alpha = 0, the score is -sim(neg); thresholds must sit in the model's similarity range."""

    alpha: float = Field(default=0.0, ge=0, le=1)
    theta_min: float = -0.23
    theta_max: float = -0.20


@register
class VlmRl(RewardMethod):
    """VLM-RL, the paper's method: CLG score (Eq. 7), normalised (Eq. 10), synthesis (Eq. 11) and Eq. 12."""

    name = "vlm_rl"
    paper_name = "VLM-RL"
    description = (
        "the paper's: CLG score alpha*sim(pos) - (1-alpha)*sim(neg), normalised on [theta_min, theta_max], "
        "sets the target speed; times centre/heading/stability factors"
    )
    needs_vlm = True
    Params = ClgParams
    params: ClgParams

    def prompts(self) -> dict[str, str]:
        """The CLG goals: `positive` unless alpha = 0, `negative` unless alpha = 1 (zero weight: left out)."""
        roles = {}
        if self.params.alpha > 0:
            roles["positive"] = self.params.positive_goal
        if self.params.alpha < 1:
            roles["negative"] = self.params.negative_goal
        return roles

    def score(self, image_embeddings: np.ndarray, text_embeddings: Mapping[str, np.ndarray]) -> np.ndarray:
        """R_CLG = alpha*sim(x, pos) - (1 - alpha)*sim(x, neg), Eq. 7 (sim: Eq. 5); a left-out goal adds 0."""
        roles = list(self.prompts())
        rows = semantic.similarities(image_embeddings, [text_embeddings[r] for r in roles]).T
        sims = dict(zip(roles, rows, strict=True))
        unused = np.zeros(len(image_embeddings))
        pos, neg, alpha = sims.get("positive", unused), sims.get("negative", unused), self.params.alpha
        return semantic.clg_score(pos, neg, alpha)

    def normalised(self, score: np.ndarray) -> np.ndarray:
        """r'_CLG in [0, 1] (Eq. 10)."""
        return semantic.normalise_score(score, self.params.theta_min, self.params.theta_max)

    def synthesis(self, score: np.ndarray, state: DrivingState) -> np.ndarray:
        """R_synthesis = r_speed * f_center * f_angle * f_stability (Eq. 11)."""
        p = self.params
        target_kmh = self.normalised(score) * p.v_max_kmh
        return (
            factors.speed_alignment(state.speed_kmh, target_kmh, p.v_max_kmh)
            * factors.centering_factor(state.lateral_offset_m, p.max_lateral_offset_m)
            * factors.angle_factor(state.heading_error_rad, p.max_heading_error_rad)
            * factors.stability_factor(state.lateral_offset_std_m, p.max_lateral_offset_std_m)
        )

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        """r' = r_task + rho * R_synthesis (Eq. 12); a failure step gets the terminal penalty instead."""
        p = self.params
        task = p.success_reward * np.atleast_1d(state.success)
        total = task + p.rho * self.synthesis(np.asarray(score), state)
        return np.where(factors.failed(state), p.terminal_penalty, total)


@register
class VlmRlPositive(VlmRl):
    """VLM-RL-pos (Table 3 ablation): alpha = 1, so the score is sim(x, pos) alone."""

    name = "vlm_rl_pos"
    paper_name = "VLM-RL-pos"
    description = "ablation of VLM-RL with the positive goal only (score = sim(pos))"
    Params = PositiveOnlyParams


@register
class VlmRlNegative(VlmRl):
    """VLM-RL-neg (Table 3 ablation): alpha = 0, so the score is -sim(x, neg) alone."""

    name = "vlm_rl_neg"
    paper_name = "VLM-RL-neg"
    description = "ablation of VLM-RL with the negative goal only (score = -sim(neg))"
    Params = NegativeOnlyParams


class BaselineParams(RewardParams):
    """What every VLM baseline shares: the reference gives them no terminal penalty (0 keeps that)."""

    terminal_penalty: float = Field(
        default=0.0, description="reward on a failure step, replacing the rest; 0 = none"
    )


def _with_penalty(reward: np.ndarray, state: DrivingState, penalty: float) -> np.ndarray:
    return (
        np.where(factors.failed(state), penalty, reward) if penalty else np.asarray(reward, dtype=np.float64)
    )


class LordParams(BaselineParams):
    """LORD: negative_goal, the prompt to stay away from (plus the shared terminal_penalty)."""

    negative_goal: str = NEGATIVE_GOAL


@register
class Lord(RewardMethod):
    """LORD (Ye et al. 2024): reward the distance from an undesired (negative) language goal only."""

    name = "lord"
    paper_name = "LORD"
    description = "1 - sim(neg): distance from the negative goal only (Eq. 6)"
    needs_vlm = True
    Params = LordParams
    params: LordParams

    def prompts(self) -> dict[str, str]:
        """Only the negative goal: LORD has no positive one."""
        return {"negative": self.params.negative_goal}

    def score(self, image_embeddings: np.ndarray, text_embeddings: Mapping[str, np.ndarray]) -> np.ndarray:
        """R_LORD = 1 - sim(x, neg) (Eq. 6)."""
        return semantic.lord_score(semantic.similarity(image_embeddings, text_embeddings["negative"]))

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        """r = R_LORD (Eq. 6), as the reference; a non-zero terminal_penalty replaces it on a failure step."""
        return _with_penalty(np.asarray(score, dtype=np.float64), state, self.params.terminal_penalty)


class LordSpeedParams(LordParams):
    """LORD-Speed: LORD's parameters plus target_speed_kmh, where the speed bonus peaks at 1."""

    target_speed_kmh: float = Field(default=20.0, gt=0, description="speed bonus 1 - |v - target|/target")


@register
class LordSpeed(Lord):
    """LORD-Speed: LORD plus a dense speed bonus, the reference's variant for driving."""

    name = "lord_speed"
    paper_name = "LORD-Speed"
    description = "LORD plus a dense speed bonus 1 - |v - target_speed_kmh|/target_speed_kmh (v in km/h)"
    Params = LordSpeedParams
    params: LordSpeedParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        """r = R_LORD + 1 - |v - v_t|/v_t, v in km/h, v_t = target_speed_kmh; terminal_penalty on failure."""
        target = self.params.target_speed_kmh
        bonus = 1.0 - np.abs(np.asarray(state.speed_kmh) - target) / target
        return _with_penalty(np.asarray(score) + bonus, state, self.params.terminal_penalty)


class TargetParams(BaselineParams):
    """Baselines scored against one prompt: target_prompt (the reference's "A car is driving safely")."""

    target_prompt: str = semantic.SAFE_DRIVING_TARGET


class VlmRmParams(TargetParams):
    """VLM-RM: target and baseline prompts; alpha, how fully x is projected onto the baseline->target line."""

    baseline_prompt: str = semantic.CAR_BASELINE
    alpha: float = Field(
        default=0.5, ge=0, le=1, description="1 = project fully onto the baseline->target line"
    )


@register
class VlmRm(RewardMethod):
    """VLM-RM (Rocamonde et al. 2023): goal-baseline regularised distance to the target embedding."""

    name = "vlm_rm"
    paper_name = "VLM-RM"
    description = (
        "goal-baseline regularised CLIP reward: 1 - |(x - t) P|^2 / 2, P = alpha*(projection onto "
        "target - baseline) + (1 - alpha)*I"
    )
    needs_vlm = True
    Params = VlmRmParams
    params: VlmRmParams

    def prompts(self) -> dict[str, str]:
        """The target and the baseline prompt; their difference is the direction x is projected onto."""
        return {"target": self.params.target_prompt, "baseline": self.params.baseline_prompt}

    def score(self, image_embeddings: np.ndarray, text_embeddings: Mapping[str, np.ndarray]) -> np.ndarray:
        """1 - 0.5*||(x - t) P||^2, P = alpha*d d^T/||d||^2 + (1 - alpha)*I, d = t - b (t, b: the prompts)."""
        return semantic.vlm_rm_score(
            image_embeddings, text_embeddings["target"], text_embeddings["baseline"], self.params.alpha
        )

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        """r = the VLM-RM score, as the reference; a non-zero terminal_penalty replaces it on failure."""
        return _with_penalty(np.asarray(score, dtype=np.float64), state, self.params.terminal_penalty)


class VlmSrParams(TargetParams):
    """VLM-SR: threshold on sim(target), reward_success above it and reward_failure at or below it."""

    threshold: float = Field(default=0.32, description="success when sim(target) exceeds it")
    reward_success: float = 1.0
    reward_failure: float = -1.0


class TargetSimilarity(RewardMethod):
    """Base of the baselines whose score is the cosine similarity to one target prompt."""

    needs_vlm = True
    params: TargetParams

    def prompts(self) -> dict[str, str]:
        """Only the target prompt."""
        return {"target": self.params.target_prompt}

    def score(self, image_embeddings: np.ndarray, text_embeddings: Mapping[str, np.ndarray]) -> np.ndarray:
        """sim(x, target), the cosine similarity of Eq. 5."""
        return semantic.similarity(image_embeddings, text_embeddings["target"])


@register
class VlmSr(TargetSimilarity):
    """VLM-SR (Baumli et al.): the target similarity thresholded into a binary success reward."""

    name = "vlm_sr"
    paper_name = "VLM-SR"
    description = "binary success reward: reward_success if sim(target) > threshold, else reward_failure"
    Params = VlmSrParams
    params: VlmSrParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        """r = reward_success if sim(target) > threshold else reward_failure; terminal_penalty on failure."""
        p = self.params
        binary = np.where(np.asarray(score) > p.threshold, p.reward_success, p.reward_failure)
        return _with_penalty(binary, state, p.terminal_penalty)


@register
class RoboClip(TargetSimilarity):
    """RoboCLIP as the paper adapts it: per-frame similarity to the target prompt, not an episode reward."""

    name = "roboclip"
    paper_name = "RoboCLIP"
    description = "dense per-frame sim(target) (the paper's adaptation of RoboCLIP's episode reward)"
    Params = TargetParams

    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        """r = sim(x, target) per frame (Eq. 5), as the reference; a non-zero terminal_penalty on failure."""
        return _with_penalty(np.asarray(score, dtype=np.float64), state, self.params.terminal_penalty)
