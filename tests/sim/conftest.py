"""Fixtures for the simulator tests: small synthetic worlds and marker rasters, made once per session."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine

from wildnav.geo import from_lonlat, pixel_to_map
from wildnav.world import generate_world

MARKER_CRS = "EPSG:3067"
MARKER_GSD = 0.15
MARKER_SIZE = 900


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 1024 x 768 px synthetic world (0.15 m/px, ETRS-TM35FIN)."""
    return generate_world(tmp_path_factory.mktemp("world") / "world.tif", size_px=(1024, 768), seed=3)


@pytest.fixture(scope="session")
def marker_raster(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    """A dark raster with Gaussian blobs at known map coordinates; returns (path, blob map x/y (N, 2))."""
    w = h = MARKER_SIZE
    cx, cy = from_lonlat(MARKER_CRS, 22.3, 60.4)
    t = Affine(MARKER_GSD, 0, float(cx) - w * MARKER_GSD / 2, 0, -MARKER_GSD, float(cy) + h * MARKER_GSD / 2)
    gx, gy = np.meshgrid(np.linspace(330, 570, 5), np.linspace(350, 550, 5))
    rng = np.random.default_rng(1)
    px = np.column_stack([gx.ravel(), gy.ravel()]) + rng.uniform(-6, 6, (25, 2))
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    acc = np.zeros((h, w))
    for bx, by in px:
        acc += np.exp(-((xx - bx) ** 2 + (yy - by) ** 2) / (2 * 2.5**2))
    img = np.full((3, h, w), 30, np.uint8)
    img[0] = np.clip(30 + 220 * acc, 0, 255).astype(np.uint8)
    path = tmp_path_factory.mktemp("markers") / "markers.tif"
    with rasterio.open(path, "w", driver="GTiff", width=w, height=h, count=3, dtype="uint8", crs=MARKER_CRS,
                       transform=t) as dst:
        dst.write(img)
    mx, my = pixel_to_map(t, px[:, 0], px[:, 1])
    return path, np.column_stack([mx, my])
