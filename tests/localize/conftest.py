"""Session fixtures for the localizer tests: one synthetic world, maps of small tiles built once per session.

The map covers the western ~60 % of the world raster, so views of the eastern part are outside the map.
Tiles are 320x256 px at 0.5 m/px (the production default is 1400x1200).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.localize.localize_synth import GSD, TILE, WORLD_SIZE, Raster, map_bbox


@pytest.fixture(scope="session", autouse=True)
def _two_threads():
    from wildnav.features import configure_threads

    configure_threads(2)


@pytest.fixture(scope="session")
def loc_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("localize")


@pytest.fixture(scope="session")
def world(loc_dir) -> Path:
    from wildnav.world import generate_world

    return generate_world(loc_dir / "world.tif", size_px=WORLD_SIZE, gsd_m=GSD, seed=7, overviews=False)


@pytest.fixture(scope="session")
def raster(world) -> Raster:
    return Raster.open(world)


def _build(world: Path, out: Path, features: str, raster: Raster) -> Path:
    from tilegen.build import build_map

    report = build_map(
        [str(world)], out, bbox=map_bbox(raster), gsd=GSD, tile_size=TILE, features=features, crs=raster.crs
    )
    assert report.complete, report
    return out


@pytest.fixture(scope="session")
def sift_map(world, raster, loc_dir) -> Path:
    return _build(world, loc_dir / "map_sift", "sift", raster)


@pytest.fixture(scope="session")
def aliked_map(world, raster, loc_dir) -> Path:
    return _build(world, loc_dir / "map_aliked", "aliked", raster)


@pytest.fixture(scope="session")
def sift_localizer(sift_map):
    from wildnav.localize import Localizer

    return Localizer(sift_map, "sift")


@pytest.fixture(scope="session")
def aliked_localizer(aliked_map):
    from wildnav.localize import Localizer

    return Localizer(aliked_map, "aliked")
