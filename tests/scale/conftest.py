"""Fixtures for the scale/tracking tests (helpers in scalekit.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.scale.scalekit import make_map
from wildnav.mapfolder import MapFolder


@pytest.fixture()
def small_map(tmp_path: Path) -> MapFolder:
    return make_map(tmp_path / "map", rows=4, cols=5)


@pytest.fixture(scope="session")
def sift_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic world raster (0.5 m/px)."""
    from wildnav.world import generate_world

    root = tmp_path_factory.mktemp("scale_world")
    return generate_world(root / "world.tif", size_px=(960, 720), gsd_m=0.5, seed=4, overviews=False)


@pytest.fixture(scope="session")
def sift_map(sift_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real map of 320x240 tiles with SIFT caches, built by ``tilegen build --features sift`` (which indexes it)."""
    from typer.testing import CliRunner

    from tilegen.cli import app as tilegen_app

    out = tmp_path_factory.mktemp("scale_map") / "map"
    res = CliRunner().invoke(tilegen_app, ["-q", "build", "--source", str(sift_world), "--out", str(out),
                                           "--tile-size", "320x240", "--features", "sift", "--workers", "1"])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="session")
def sift_flight(sift_world: Path, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two simulated drone photos (JPEG with DJI XMP and capture times) over the world."""
    from wildnav.simulate import simulate_flight

    shots = simulate_flight(sift_world, tmp_path_factory.mktemp("scale_shots"), count=2, altitude_m=80.0,
                            width=320, seed=1)
    return [Path(s.path) for s in shots]
