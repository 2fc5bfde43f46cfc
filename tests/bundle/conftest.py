"""Fixtures for the flight-bundle tests: one small real map (SIFT caches + tile index) and a short flight.

The same recipe as tests/scale/conftest.py (``tilegen build`` of a synthetic world into 320x240 tiles).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def bundle_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from wildnav.world import generate_world

    root = tmp_path_factory.mktemp("bundle_world")
    return generate_world(root / "world.tif", size_px=(640, 480), gsd_m=0.5, seed=4, overviews=False)


@pytest.fixture(scope="session")
def built_map(bundle_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real map built by ``tilegen build --features sift`` (which also writes its tile index). Do not modify."""
    from typer.testing import CliRunner

    from tilegen.cli import app as tilegen_app

    out = tmp_path_factory.mktemp("bundle_map") / "field"
    res = CliRunner().invoke(tilegen_app, ["-q", "build", "--source", str(bundle_world), "--out", str(out),
                                           "--tile-size", "320x240", "--features", "sift", "--workers", "1"])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture()
def map_copy(built_map: Path, tmp_path: Path) -> Path:
    """A private copy of the map (mtimes kept, so its tile index stays fresh) for tests that change it."""
    dst = tmp_path / "maps" / built_map.name
    shutil.copytree(built_map, dst, copy_function=shutil.copy2)
    return dst


@pytest.fixture(scope="session")
def flight(bundle_world: Path, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two simulated drone photos (JPEG with DJI XMP) over the world."""
    from wildnav.simulate import simulate_flight

    shots = simulate_flight(bundle_world, tmp_path_factory.mktemp("bundle_shots"), count=2, altitude_m=80.0,
                            width=320, seed=1)
    return [Path(s.path) for s in shots]
