"""Fixtures for the scale/tracking tests (helpers in scalekit.py). The real SIFT map is the session's shared
``small_world_map`` (tests/conftest.py); its photos are simulated here."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.scale.scalekit import make_map
from wildnav.mapformat import MapFolder


@pytest.fixture()
def small_map(tmp_path: Path) -> MapFolder:
    return make_map(tmp_path / "map", rows=4, cols=5)


@pytest.fixture(scope="session")
def sift_flight(small_world: Path, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two simulated drone photos (JPEG with DJI XMP and capture times) over the shared small world."""
    from wildnav.simulate import simulate_flight

    shots = simulate_flight(small_world, tmp_path_factory.mktemp("scale_shots"), count=2, altitude_m=80.0,
                            width=320, seed=1)
    return [Path(s.path) for s in shots]
