"""Helpers for the feature tests: small georeferenced map folders written with rasterio."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rasterio
from affine import Affine
from rasterio.enums import ColorInterp

from wildnav.features.synthetic import textured_image
from wildnav.geo import LngLatBbox
from wildnav.mapformat import MapFolder, MapManifest, TileRecord, sha256_file, tile_id

TILE_W, TILE_H = 480, 400
CRS = "EPSG:32635"
GSD = 0.5


def write_tile(path: Path, rgb: np.ndarray, valid: np.ndarray, transform: Affine) -> None:
    """A tile GeoTIFF in the map-folder layout: RGB + internal mask."""
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = rgb.shape[:2]
    profile = {"driver": "GTiff", "width": w, "height": h, "count": 3, "dtype": "uint8", "crs": CRS,
               "transform": transform, "photometric": "RGB"}
    with rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True), rasterio.open(path, "w", **profile) as dst:
        dst.colorinterp = (ColorInterp.red, ColorInterp.green, ColorInterp.blue)
        dst.write(np.transpose(rgb, (2, 0, 1)))
        dst.write_mask(np.where(valid, 255, 0).astype(np.uint8))


def make_map(root: Path, rows: int = 1, cols: int = 2, seed: int = 0, masked: bool = True,
             uniform: tuple[str, ...] = ()) -> tuple[MapFolder, MapManifest]:
    """A small map folder (rows x cols tiles of 480x400 px at 0.5 m): last tile half nodata when ``masked``."""
    folder = MapFolder(root)
    big = textured_image(cols * TILE_W, rows * TILE_H, seed=seed)
    x0, y0 = 500000.0, 4500000.0
    tiles = []
    for r in range(rows):
        for c in range(cols):
            tid = tile_id(r, c)
            rgb = big[r * TILE_H : (r + 1) * TILE_H, c * TILE_W : (c + 1) * TILE_W].copy()
            valid = np.ones((TILE_H, TILE_W), bool)
            if masked and (r, c) == (rows - 1, cols - 1):
                valid[:, TILE_W // 2 :] = False
                rgb[~valid] = 0
            if tid in uniform:
                rgb[:] = 120
            transform = Affine(GSD, 0, x0 + c * TILE_W * GSD, 0, -GSD, y0 - r * TILE_H * GSD)
            path = folder.tile_path(tid)
            write_tile(path, rgb, valid, transform)
            tiles.append(TileRecord(
                id=tid, file=str(path.relative_to(root)), row=r, col=c, width=TILE_W, height=TILE_H,
                transform=tuple(transform)[:6], corners=TileRecord.corners_for(transform, CRS, TILE_W, TILE_H),
                valid_fraction=float(valid.mean()), sha256=sha256_file(path)))
    manifest = MapManifest(name=root.name, crs=CRS, gsd_m=GSD, tile_width=TILE_W, tile_height=TILE_H, overlap=0.0,
                           bbox=LngLatBbox(27.0, 40.6, 27.01, 40.61), tiles=tiles, complete=True)
    folder.save(manifest)
    return folder, manifest
