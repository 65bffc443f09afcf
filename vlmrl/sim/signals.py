"""Traffic-light cycles: the groups of each junction take turns being green, as CARLA's light groups do.

Each group (an OpenDRIVE controller, `LaneGraph.signal_group`) runs green, yellow, then red for the
all-red clearance, and hands over to the next group of its junction (`LaneGraph.signal_junction`);
every other group of the junction is red meanwhile. A junction with n groups thus cycles in
n * (GREEN_S + YELLOW_S + RED_S). Each junction starts at a seeded offset into its cycle, so junctions
do not switch in step.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from vlmrl.core.world import SignalState

if TYPE_CHECKING:
    from vlmrl.core.graph import LaneGraph

# CARLA's default timings of one controller's stage, in s: 10 green, 3 yellow ("amber"), 2 red (the
# defaults of FTrafficLightTiming's GreenDuration, AmberDuration and RedDuration in CARLA's
# MapLogicParser.h). A group's red lasts its own 2 s plus the other groups' stages, as CARLA issue #7684
# works out for its light groups.
GREEN_S = 10.0
YELLOW_S = 3.0
RED_S = 2.0
STAGE_S = GREEN_S + YELLOW_S + RED_S
_BOUNDS_S = np.array([GREEN_S, GREEN_S + YELLOW_S])  # into a group's turn: green before, yellow, then red
_STATE_OF_PART = np.array([SignalState.GREEN, SignalState.YELLOW, SignalState.RED], dtype=np.int64)
# Stream of SeedSequence(seed) the phase offsets are drawn from, apart from the world's other streams.
OFFSET_STREAM = 0x5167


class SignalCycle:
    """The states (S,) of a map's lights at any time, for seeded per-junction phase offsets."""

    def __init__(self, graph: LaneGraph) -> None:
        group = np.asarray(graph.signal_group, dtype=np.int64)
        junction = np.asarray(graph.signal_junction, dtype=np.int64)
        # A light outside any junction forms a junction of its own.
        key = np.where(junction >= 0, junction, -1 - np.arange(len(group)))
        _, junction_number = np.unique(key, return_inverse=True)
        self.junction = junction_number.astype(np.int64)  # int64 (S,) each light's junction number 0..J-1
        n_junctions = int(self.junction.max(initial=-1)) + 1
        # The group's turn within its junction: its rank among the junction's group numbers.
        self.turn = np.zeros(len(group), dtype=np.int64)  # int64 (S,) its group's turn, 0 = green first
        n_groups = np.zeros(n_junctions, dtype=np.int64)
        for j in range(n_junctions):
            members = self.junction == j
            ranks = np.unique(group[members], return_inverse=True)
            self.turn[members] = ranks[1]
            n_groups[j] = len(ranks[0])
        self.cycle_s = (n_groups * STAGE_S).astype(np.float64)  # float64 (J,) s, each junction's cycle
        self.offset_s = np.zeros(n_junctions)  # float64 (J,) s into its cycle at time 0
        self._light_cycle_s = self.cycle_s[self.junction]
        self._turn_start_s = self.turn * STAGE_S  # float64 (S,) s into the cycle its group turns green

    @property
    def n_junctions(self) -> int:
        """Number of junctions whose lights take turns."""
        return len(self.cycle_s)

    def reset(self, seed: int | None) -> None:
        """Draw each junction's phase offset, uniform over its cycle, from the seed's own stream."""
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(OFFSET_STREAM,)))
        self.offset_s = rng.uniform(0.0, self.cycle_s)

    def states(self, time_s: float) -> np.ndarray:
        """SignalState (S,) int64 of every light at time_s."""
        # s since this light's group last turned green; past its own stage it is red for the others' turns.
        since = (time_s + self.offset_s[self.junction] - self._turn_start_s) % self._light_cycle_s
        return _STATE_OF_PART[np.searchsorted(_BOUNDS_S, since, side="right")]
