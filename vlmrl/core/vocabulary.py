"""The project's shared vocabulary: traffic densities and the paper's contrasting language goals."""

from __future__ import annotations

import numpy as np

from vlmrl.core.errors import UserError

# Background vehicles per density name (the paper's Sec. 5.7: empty, regular 20, dense 40).
TRAFFIC_DENSITIES = {"empty": 0, "regular": 20, "dense": 40}

# The paper's contrasting language goals (Sec. 4.2).
POSITIVE_GOAL = "The road is clear with no car accidents"
NEGATIVE_GOAL = "Two cars have collided with each other on the road"


def density_list(values: list[str], flag: str) -> tuple[str, ...]:
    """Density names from the values of command-line option `flag`, each possibly comma-separated
    (`regular,dense` or `regular dense`); UserError when they name none (`,`)."""
    names = tuple(part.strip() for value in values for part in value.split(",") if part.strip())
    if not names:
        raise UserError(
            f"{flag} {' '.join(values)!r} names no density: use some of {', '.join(TRAFFIC_DENSITIES)}"
        )
    return names


def traffic_count(traffic: str | int) -> int:
    """Number of background vehicles for a density name (empty/regular/dense) or a count."""
    if isinstance(traffic, bool):
        raise UserError(
            f"unknown traffic density {traffic!r}: use one of {', '.join(TRAFFIC_DENSITIES)} or a count"
        )
    if isinstance(traffic, int | np.integer):
        if traffic < 0:
            raise UserError(f"traffic count must be >= 0, got {traffic}")
        return int(traffic)
    if traffic not in TRAFFIC_DENSITIES:
        raise UserError(f"unknown traffic density {traffic!r}: use one of {', '.join(TRAFFIC_DENSITIES)}")
    return TRAFFIC_DENSITIES[traffic]
