"""Traffic-light stop lines ahead of the background vehicles, and which of them a vehicle must stop at.

A light governs entering a junction connector (`LaneGraph.signal_lanes`); its stop line lies across
the connector's start. Each vehicle looks for the first governed connector on its path whose start its
front bumper has not reached: it stops there on red, and on yellow while it can still stop braking at
its comfortable deceleration (else it clears the junction during yellow and the all-red that follows).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlmrl.core.world import SignalState
from vlmrl.sim.idm import IdmParams
from vlmrl.sim.traffic.fleet import Fleet
from vlmrl.sim.traffic.leaders import LEADER_COLUMNS

WAIT_RANGE_M = 60.0  # vehicles this close before a line they must stop at are waiting for its light


@dataclass(eq=False)
class SignalStops:
    """Each vehicle's next stop line this step and whether it must stop there."""

    line_m: np.ndarray  # float64 (N,) m from the front bumper to the next stop line on the path; inf: none
    signal: np.ndarray  # int64 (N,) the light of that line (LaneGraph.signals index), -1: none
    red: np.ndarray  # bool (N,) that line's light is red
    stop: np.ndarray  # bool (N,) the vehicle must stop at that line (red, or a yellow it can stop for)


class StopLines:
    """The stop lines of one map: which light, if any, governs entering each lane."""

    def __init__(self, n_lanes: int, signal_lanes: np.ndarray) -> None:
        rows = np.asarray(signal_lanes, dtype=np.int64).reshape(-1, 2)
        self.lane_signal = np.full(n_lanes, -1, dtype=np.int64)  # int64 (L,) light of each lane, -1: none
        self.lane_signal[rows[:, 1]] = rows[:, 0]

    def find(self, fleet: Fleet, states: np.ndarray, idm: IdmParams) -> SignalStops:
        """The next stop line of every vehicle within its first LEADER_COLUMNS path lanes, given the
        lights' SignalState (S,)."""
        signal = self.lane_signal[fleet.path[:, 1:LEADER_COLUMNS]]
        line = fleet.path_start[:, 1:LEADER_COLUMNS] - (fleet.s + fleet.extent[:, 0])[:, None]
        ahead = (signal >= 0) & (line >= 0.0)
        column = np.argmax(ahead, axis=1)
        rows = np.arange(fleet.n)
        found = ahead[rows, column] & fleet.active
        line_m = np.where(found, line[rows, column], np.inf)
        light = np.where(found, signal[rows, column], -1)
        state = np.where(found, states[np.maximum(light, 0)], int(SignalState.GREEN))
        red = state == int(SignalState.RED)
        can_stop = fleet.speed * fleet.speed <= 2.0 * idm.comfort_decel_ms2 * line_m
        stop = red | ((state == int(SignalState.YELLOW)) & can_stop)
        return SignalStops(line_m, light, red, stop)


def red_light_runs(stops: SignalStops, moved_m: np.ndarray) -> int:
    """Vehicles whose front bumper crossed their stop line this step (moving moved_m (N,) m) on red."""
    return int((stops.red & (moved_m > stops.line_m)).sum())
