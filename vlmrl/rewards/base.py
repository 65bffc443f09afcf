"""The reward-method contract and its registry: every method of the paper is one named, typed entry.

A method turns image embeddings into a raw semantic score (`score`, None for expert rewards) and that
score plus the vehicle state into the reward (`reward`). Both are pure and vectorised over a batch.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from vlmrl.core.encoder import Encoder
from vlmrl.core.errors import UserError
from vlmrl.core.state import DrivingState


class RewardParams(BaseModel):
    """Base of every method's parameters: unknown names are errors, values are typed, checked and finite."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class RewardMethod(ABC):
    """One reward of the paper, configured by its `Params`."""

    name: ClassVar[str]  # registry key, as configs write it (`vlm_rl`, `chen`, ...)
    paper_name: ClassVar[str]  # as the paper's tables write it
    description: ClassVar[str]  # one line for `vlmrl rewards list`
    needs_vlm: ClassVar[bool]
    Params: ClassVar[type[RewardParams]]

    def __init__(self, params: RewardParams | None = None) -> None:
        self.params = params if params is not None else self.Params()

    def prompts(self) -> dict[str, str]:
        """The language prompts the score needs, by role (`positive`, `negative`, `target`, `baseline`)."""
        return {}

    def embed_prompts(self, encoder: Encoder) -> dict[str, np.ndarray]:
        """The (D,) unit embedding of each prompt role, from the encoder's per-prompt cache."""
        roles = self.prompts()
        rows = encoder.encode_text(list(roles.values()))
        return dict(zip(roles, rows, strict=True))

    def score(
        self, image_embeddings: np.ndarray, text_embeddings: Mapping[str, np.ndarray]
    ) -> np.ndarray | None:
        """Raw semantic score (N,) from unit image embeddings (N, D); None for methods without a VLM."""
        return None

    @abstractmethod
    def reward(self, score: np.ndarray | None, state: DrivingState) -> np.ndarray:
        """Reward (N,) float64 from the score and the batched vehicle state."""


REGISTRY: dict[str, type[RewardMethod]] = {}


def register(cls: type[RewardMethod]) -> type[RewardMethod]:
    """Class decorator adding a method to the registry under its `name`."""
    if cls.name in REGISTRY:
        raise ValueError(f"reward method {cls.name!r} registered twice")
    REGISTRY[cls.name] = cls
    return cls


def create_reward_method(name: str, params: Mapping[str, Any] | None = None) -> RewardMethod:
    """Build a registered method with validated params; `UserError` on an unknown name or parameter."""
    cls = REGISTRY.get(name)
    if cls is None:
        raise UserError(f"unknown reward method {name!r}: use one of {', '.join(sorted(REGISTRY))}")
    try:
        typed = cls.Params.model_validate(dict(params or {}))
    except ValidationError as exc:
        raise UserError(f"reward method {name!r}: {_describe(exc, cls.Params)}") from None
    return cls(typed)


def _describe(exc: ValidationError, params: type[RewardParams]) -> str:
    first = exc.errors()[0]
    if not first["loc"]:  # a check across several params
        return first["msg"].removeprefix("Value error, ")
    key = ".".join(str(part) for part in first["loc"])
    if first["type"] == "extra_forbidden":
        return f"unknown param {key!r}: known params are {', '.join(params.model_fields)}"
    return f"param {key!r}: {first['msg'].lower()} (got {first.get('input')!r})"


def reward_method_from_config(config: Any) -> RewardMethod:
    """The method an ExperimentConfig selects; its `vlm` goals fill the CLG roles unless params set them."""
    cls = REGISTRY.get(config.reward.method)
    params = dict(config.reward.params)
    if cls is not None:
        goals = {"positive_goal": config.vlm.positive_goal, "negative_goal": config.vlm.negative_goal}
        for key, goal in goals.items():
            if key in cls.Params.model_fields:
                params.setdefault(key, goal)
    return create_reward_method(config.reward.method, params)
