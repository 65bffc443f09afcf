"""Shared test helpers: CARLA's own towns from ../shared/maps/carla, skipped with a reason when absent."""

from pathlib import Path

import pytest

SHARED_CARLA_MAPS = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "carla"


def shared_map_path(name: str) -> Path:
    """Path of CARLA's `<name>.xodr` (e.g. "Town02") in ../shared/maps/carla; skips the test when absent."""
    path = SHARED_CARLA_MAPS / f"{name}.xodr"
    if not path.is_file():
        pytest.skip(f"{path} not present (CARLA's towns are not shipped with vlmrl)")
    return path
