"""Fixtures for the flight-bundle tests: one small real map (SIFT caches + tile index) and a short flight.

The recipe of the session's shared ``small_world_map`` (tests/worldkit.py: ``tilegen build`` of a synthetic
world into 320x240 tiles), on a smaller world: 640 x 480 px (9 tiles, not 20), since these tests pack, push and
verify the map many times and each costs time in proportion to its tiles.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.worldkit import assert_unchanged, build_sift_map, copy_map, make_world, tree_state


@pytest.fixture(scope="session")
def bundle_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_world(tmp_path_factory.mktemp("bundle_world") / "world.tif", size_px=(640, 480))


@pytest.fixture(scope="session")
def built_map(bundle_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A real map built by ``tilegen build --features sift`` (which also writes its tile index). Shared, so never
    changed (checked when the session ends): a test that changes it takes ``map_copy``."""
    out = build_sift_map(bundle_world, tmp_path_factory.mktemp("bundle_map") / "field")
    before = tree_state(out)
    yield out
    assert_unchanged(out, before, "map_copy")


@pytest.fixture()
def map_copy(built_map: Path, tmp_path: Path) -> Path:
    """A private copy of the map (mtimes kept, so its tile index stays fresh) for tests that change it."""
    return copy_map(built_map, tmp_path / "maps" / built_map.name)


@pytest.fixture(scope="session")
def flight(bundle_world: Path, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two simulated drone photos (JPEG with DJI XMP) over the world."""
    from wildnav.simulate import simulate_flight

    shots = simulate_flight(bundle_world, tmp_path_factory.mktemp("bundle_shots"), count=2, altitude_m=80.0,
                            width=320, seed=1)
    return [Path(s.path) for s in shots]
