"""Render one output tile from its sources: windowed, reprojected reads into an RGB array plus a mask.

Every renderer returns ``(rgb, valid)`` with ``rgb`` a ``(3, H, W)`` uint8 array and ``valid`` a
``(H, W)`` bool array (False = nodata). Sources are composited in order: an earlier source wins, a later
one only fills the pixels still invalid.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
import rasterio
from affine import Affine
from pyproj import CRS
from rasterio.enums import ColorInterp, Resampling
from rasterio.errors import RasterioError
from rasterio.vrt import WarpedVRT

from tilegen.sources import RasterFile
from wildnav.errors import SourceError

log = logging.getLogger(__name__)

# GDAL's block cache defaults to 5 % of RAM (1.2 GB on a 24 GB machine) and a long build fills it: cap it
# (MB) so that a build's memory stays small whatever the raster size. Set before the first read.
os.environ.setdefault("GDAL_CACHEMAX", "256")

RESAMPLING = {"nearest": Resampling.nearest, "bilinear": Resampling.bilinear, "cubic": Resampling.cubic}


@lru_cache(maxsize=16)
def _open(path: str) -> rasterio.io.DatasetReader:
    """A per-process cache of open datasets (reads are windowed, so this stays small)."""
    return rasterio.open(path)


def close_cached() -> None:
    """Forget the datasets cached by this process (they close when garbage-collected)."""
    _open.cache_clear()


def _rgb_indexes(ds: rasterio.io.DatasetReader) -> tuple[list[int], int | None]:
    """Band indexes to read as R, G, B, and the alpha band index if the source has one."""
    interp = list(ds.colorinterp)
    alpha = interp.index(ColorInterp.alpha) + 1 if ColorInterp.alpha in interp else None
    if ds.count == 4 and alpha is None:
        alpha = 4  # RGBA written without colour interpretation
    color = [i for i in range(1, ds.count + 1) if i != alpha]
    if len(color) >= 3:
        return color[:3], alpha
    return [color[0]] * 3, alpha


def render_raster(
    files: Sequence[RasterFile],
    crs: CRS | str,
    transform: Affine,
    width: int,
    height: int,
    resampling: str = "bilinear",
    src_nodata: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Warp the given rasters (in order of priority) onto one output tile.

    ``src_nodata`` overrides the rasters' own nodata value (for files that fill their edges with, say,
    black without declaring it): pixels whose bands all equal it are masked.
    """
    rgb: np.ndarray | None = None
    valid: np.ndarray | None = None
    dst_crs = CRS.from_user_input(crs)
    for f in files:
        try:
            src = _open(f.path)
            bands, alpha = _rgb_indexes(src)
            extra = {"src_nodata": src_nodata, "nodata": src_nodata} if src_nodata is not None else {}
            with WarpedVRT(
                src,
                **extra,
                crs=dst_crs,
                transform=transform,
                width=width,
                height=height,
                resampling=RESAMPLING[resampling],
                add_alpha=alpha is None,
            ) as vrt:
                alpha_idx = alpha if alpha is not None else vrt.count
                data = vrt.read([*bands, alpha_idx])  # one warp for colour and validity
        except RasterioError as exc:
            raise SourceError(f"cannot read raster {f.path}: {exc}") from exc
        mask = data[3] > 0
        colour = data[:3]
        if colour.dtype != np.uint8:
            colour = _to_uint8(colour, f.stretch or (0.0, 255.0))
        if rgb is None or valid is None:
            rgb, valid = np.ascontiguousarray(colour), mask
        else:
            fill = mask & ~valid
            np.copyto(rgb, colour, where=fill[None])
            valid |= fill
        if valid.all():
            break
    if rgb is None or valid is None:
        return np.zeros((3, height, width), np.uint8), np.zeros((height, width), bool)
    rgb *= valid[None]  # nodata is 0 under the mask
    return rgb, valid


def _to_uint8(data: np.ndarray, stretch: tuple[float, float]) -> np.ndarray:
    """Map a non-8-bit image to 0..255 linearly from the raster's (low, high) stretch (same for every tile)."""
    lo, hi = stretch
    scale = 255.0 / (hi - lo) if hi > lo else 1.0
    return np.clip((data.astype(np.float32) - lo) * scale, 0, 255).astype(np.uint8)
