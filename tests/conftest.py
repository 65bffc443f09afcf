"""Shared test helpers: CARLA's own towns from ../shared/maps/carla, skipped with a reason when absent."""

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

SHARED_CARLA_MAPS = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "carla"


def shared_map_path(name: str) -> Path:
    """Path of CARLA's `<name>.xodr` (e.g. "Town02") in ../shared/maps/carla; skips the test when absent."""
    path = SHARED_CARLA_MAPS / f"{name}.xodr"
    if not path.is_file():
        pytest.skip(f"{path} not present (CARLA's towns are not shipped with vlmrl)")
    return path


@pytest.fixture(scope="session", autouse=True)
def _isolated_map_cache(tmp_path_factory: pytest.TempPathFactory):
    """Compiled maps go to a per-session folder, never into the user's ~/.cache."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("VLMRL_CACHE_DIR", str(tmp_path_factory.mktemp("map-cache")))
        yield


@contextmanager
def only_cpus(cpus: set[int]) -> Iterator[None]:
    """This process under a real CPU affinity mask of `cpus` (as a `taskset` gives), restored afterwards."""
    everything = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cpus)
    try:
        yield
    finally:
        os.sched_setaffinity(0, everything)


def straight_road_xodr(lane_type: str = "driving", length_m: float = 100.0) -> str:
    """A one-road OpenDRIVE network: one lane each way, dead ends at both ends (nothing is reachable back)."""
    lane = (
        '<lane id="{}" type="%s" level="false"><link/><width sOffset="0" a="3.5" b="0" c="0" d="0"/></lane>'
    )
    lane %= lane_type
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n<OpenDRIVE>\n'
        '  <header revMajor="1" revMinor="4" name="straight" version="1">\n'
        "    <geoReference><![CDATA[+proj=tmerc +lat_0=0 +lon_0=0]]></geoReference>\n  </header>\n"
        f'  <road name="straight" length="{length_m}" id="1" junction="-1"><link/>\n'
        f'    <planView><geometry s="0" x="0" y="0" hdg="0" length="{length_m}"><line/></geometry></planView>\n'
        '    <lanes><laneSection s="0">\n'
        f"      <left>{lane.format(1)}</left>\n"
        '      <center><lane id="0" type="none" level="false"/></center>\n'
        f"      <right>{lane.format(-1)}</right>\n"
        "    </laneSection></lanes>\n  </road>\n</OpenDRIVE>\n"
    )


# Maps every lane-graph test runs on: CARLA's towns from shared, and every town shipped in the package.
CARLA_TOWNS = ("Town01", "Town02")
MAP_CASES = [*CARLA_TOWNS] + sorted(
    p.stem for p in (Path(__file__).resolve().parents[1] / "vlmrl" / "maps" / "towns").glob("*.xodr")
)
_lane_graphs: dict = {}


@pytest.fixture(params=MAP_CASES)
def lane_graph(request: pytest.FixtureRequest):
    """The compiled LaneGraph of one map case (compiled once per session)."""
    from vlmrl.maps import load_map

    name = request.param
    if name not in _lane_graphs:
        _lane_graphs[name] = load_map(shared_map_path(name) if name in CARLA_TOWNS else name)
    return _lane_graphs[name]
