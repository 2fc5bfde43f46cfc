"""Fixtures for the scale/tracking tests: small map folders whose caches are written here.

The index reads caches through a loader; these tests write plain ``.npz`` files at the map's cache paths
(random unit descriptors, distinct per tile) so they run in milliseconds without model weights.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from affine import Affine

from wildnav.features.base import Features
from wildnav.geo import LngLatBbox, to_lonlat
from wildnav.mapformat import MapFolder, MapManifest, TileRecord, tile_id

CRS = "EPSG:32635"  # UTM 35N (Helsinki region, like the paper's flights)
ORIGIN = (385_000.0, 6_672_000.0)  # top-left of the map, metres
GSD = 0.5
TILE_W, TILE_H = 200, 160  # pixels -> 100 m x 80 m tiles


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def make_map(root: Path, rows: int, cols: int, per_tile: int = 200, dim: int = 32, seed: int = 0) -> MapFolder:
    """A map folder of ``rows x cols`` non-overlapping tiles with random-descriptor caches under conf 'fake'."""
    rng = np.random.default_rng(seed)
    folder = MapFolder(root)
    folder.tiles_dir.mkdir(parents=True, exist_ok=True)
    tiles = []
    for r in range(rows):
        for c in range(cols):
            tid = tile_id(r, c)
            tr = Affine(GSD, 0, ORIGIN[0] + c * TILE_W * GSD, 0, -GSD, ORIGIN[1] - r * TILE_H * GSD)
            tiles.append(
                TileRecord(tid, f"tiles/{tid}.tif", r, c, TILE_W, TILE_H, tuple(tr)[:6],
                           TileRecord.corners_for(tr, CRS, TILE_W, TILE_H), 1.0, "0" * 64)
            )
            write_cache(folder, tid, unit(rng.normal(size=(per_tile, dim))), rng)
    lon0, lat0 = to_lonlat(CRS, ORIGIN[0], ORIGIN[1] - rows * TILE_H * GSD)
    lon1, lat1 = to_lonlat(CRS, ORIGIN[0] + cols * TILE_W * GSD, ORIGIN[1])
    manifest = MapManifest("test", CRS, GSD, TILE_W, TILE_H, 0.0,
                           LngLatBbox(float(lon0), float(lat0), float(lon1), float(lat1)), tiles=tiles, complete=True)
    folder.save(manifest)
    return folder


def write_cache(folder: MapFolder, tid: str, desc: np.ndarray, rng: np.random.Generator) -> Path:
    path = folder.cache_path("fake", tid)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = len(desc)
    np.savez(path, keypoints=rng.uniform(0, 150, (n, 2)).astype(np.float32),
             scores=rng.uniform(0, 1, n).astype(np.float32), descriptors=desc.astype(np.float16),
             image_size=np.array([TILE_W, TILE_H]))
    return path


def read_cache(folder: MapFolder, tid: str) -> Features:
    with np.load(folder.cache_path("fake", tid), allow_pickle=False) as z:
        return Features(z["keypoints"], z["scores"], z["descriptors"].astype(np.float32), tuple(z["image_size"]))


def write_in_two_halves(path: Path, data: bytes, pause_s: float) -> None:
    """Write ``data`` to ``path`` as a camera might: half of it, a pause, the rest (a file seen mid-write)."""
    with open(path, "wb") as fh:
        fh.write(data[: len(data) // 2])
        fh.flush()
        time.sleep(pause_s)
        fh.write(data[len(data) // 2 :])
