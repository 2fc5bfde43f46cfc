"""Write output tiles as deterministic RGB GeoTIFFs with an internal mask band.

Layout: 3 bands uint8 (RGB, PHOTOMETRIC=RGB), DEFLATE with horizontal predictor, 256x256 internal tiles,
pixel-is-area, an internal 1-bit mask (GDAL ``.msk`` inside the file: nodata is masked, the RGB under it is
0), no timestamps, so that the same pixels always give the same bytes (and the same sha256).
"""

from __future__ import annotations

import errno
from pathlib import Path

import numpy as np
import rasterio
from affine import Affine
from pyproj import CRS
from rasterio.enums import ColorInterp

from wildnav.atomic import atomic_path
from wildnav.errors import SourceError

TIFF_PROFILE = {
    "driver": "GTiff",
    "dtype": "uint8",
    "count": 3,
    "compress": "deflate",
    "predictor": 2,
    "zlevel": 6,
    "tiled": True,
    "blockxsize": 256,
    "blockysize": 256,
    "photometric": "RGB",
    "interleave": "pixel",
}


def write_tile_tiff(
    path: Path,
    rgb: np.ndarray,
    valid: np.ndarray,
    transform: Affine,
    crs: CRS | str,
    *,
    description: str = "",
    copyright: str = "",
) -> None:
    """Write ``rgb`` (3, H, W) with mask ``valid`` (H, W) to ``path`` atomically."""
    _, height, width = rgb.shape
    profile = {**TIFF_PROFILE, "width": width, "height": height, "transform": transform}
    profile["crs"] = CRS.from_user_input(crs)
    try:
        with (
            atomic_path(path) as tmp,
            rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True, GDAL_PAM_ENABLED=False),
            rasterio.open(tmp, "w", **profile) as dst,
        ):
            dst.colorinterp = (ColorInterp.red, ColorInterp.green, ColorInterp.blue)
            dst.write(rgb)
            dst.write_mask(np.where(valid, 255, 0).astype(np.uint8))
            tags = {"TIFFTAG_SOFTWARE": "tilegen"}
            if description:
                tags["TIFFTAG_IMAGEDESCRIPTION"] = description
            if copyright:
                tags["TIFFTAG_COPYRIGHT"] = copyright
            dst.update_tags(**tags)
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise SourceError(f"disk full while writing {path}; free space and re-run to resume") from exc
        raise SourceError(f"cannot write {path}: {exc}") from exc
    except rasterio.errors.RasterioError as exc:
        msg = str(exc)
        if "No space left" in msg:
            raise SourceError(f"disk full while writing {path}; free space and re-run to resume") from exc
        raise SourceError(f"cannot write {path}: {msg}") from exc


def read_tile_tiff(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a tile back as ``(rgb (3,H,W) uint8, valid (H,W) bool)``."""
    with rasterio.open(path) as ds:
        return ds.read([1, 2, 3]), ds.dataset_mask() > 0
