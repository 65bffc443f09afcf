"""Errors of the CARLA backend that callers tell apart (the lost-server one is core's WorldConnectionLost)."""

from __future__ import annotations

from vlmrl.core.errors import WorldConnectionLost


class SensorTimeout(WorldConnectionLost):
    """A sensor that delivers every frame (the camera) stayed silent past carla.sensor_timeout_s: the server
    stalled, so training treats it as a lost server (checkpoint, exit, resume)."""
