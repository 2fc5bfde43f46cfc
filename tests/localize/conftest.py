"""Session fixtures for the localizer tests: one synthetic world, maps of small tiles built once per session.

The map covers the western ~60 % of the world raster, so views of the eastern part are outside the map.
Tiles are 320x256 px at 0.5 m/px (the production default is 1400x1200).
"""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from tests.localize.localize_synth import (
    GSD,
    TILE,
    WORLD_SIZE,
    Raster,
    map_bbox,
    render_view,
    truth_lonlat,
    write_dji_jpeg,
)
from wildnav.camera import CameraModel, CameraPose

FLIGHT_CAM = CameraModel.from_diagonal_fov(640, 480, 80.0)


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
    from wildnav.localize import single_localizer

    return single_localizer(sift_map, "sift")


@pytest.fixture(scope="session")
def aliked_localizer(aliked_map):
    from wildnav.localize import single_localizer

    return single_localizer(aliked_map, "aliked")


@pytest.fixture(scope="module")
def flight(tmp_path_factory, raster: Raster) -> tuple[Path, Path, dict[str, tuple[float, float]]]:
    """Four photos (three over the map, one outside it; 30 s apart, plausible speeds) with EXIF time and DJI XMP,
    a corrupt file, a truth CSV."""
    folder = tmp_path_factory.mktemp("flight")
    poses = {
        "p3.jpg": (0.22, 0.40, 100.0, 20.0, "2024:05:01 10:01:00"),
        "p1.jpg": (0.30, 0.55, 90.0, 300.0, "2024:05:01 10:00:00"),
        "p2.jpg": (0.40, 0.45, 110.0, 150.0, "2024:05:01 10:00:30"),
        "p4.jpg": (0.88, 0.50, 100.0, 90.0, "2024:05:01 10:01:30"),
    }
    truth: dict[str, tuple[float, float]] = {}
    for name, (fx, fy, alt, heading, when) in poses.items():
        e, n = raster.xy(fx, fy)
        pose = CameraPose(e, n, alt, heading, -88.0, 1.0)
        write_dji_jpeg(folder / name, render_view(raster, FLIGHT_CAM, pose), FLIGHT_CAM, pose, when=when)
        truth[name] = truth_lonlat(raster, pose)
    (folder / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe1 not really a jpeg")
    truth_csv = folder.parent / "truth.csv"
    with open(truth_csv, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["filename", "latitude", "longitude"])
        for name, (lon, lat) in truth.items():
            if name != "p2.jpg":  # a missing row
                w.writerow([name, lat, lon])
    return folder, truth_csv, truth
