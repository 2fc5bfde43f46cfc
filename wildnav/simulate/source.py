"""Sources for the simulator: a georeferenced raster or a map folder's tiles, read by window at a chosen
resolution."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
from affine import Affine
from pyproj import CRS
from rasterio.enums import Resampling
from rasterio.windows import Window

from wildnav.errors import MapFormatError, SourceError
from wildnav.geo import GEOD, WGS84, transformer
from wildnav.mapformat import MANIFEST_NAME, MapFolder, is_bundle_file, open_layers, require_full_imagery

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------------------
# Sources: a raster file or a map folder's tiles, read by window at a chosen resolution
# ---------------------------------------------------------------------------------------------------------


class GeoSource:
    """Read-only access to georeferenced RGB imagery: one raster file, or all tiles of a map folder (a refreshed map:
    where its newest layer has pixels, those)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._datasets: list[Any] = []
        try:
            if self.path.is_dir():
                if not (self.path / MANIFEST_NAME).is_file():
                    raise MapFormatError(f"{self.path} is not a map folder ({MANIFEST_NAME} is missing)")
                folder = MapFolder(self.path)
                manifest = folder.load()
                if not manifest.tiles:
                    raise MapFormatError(f"map {self.path} has no tiles")

                require_full_imagery(folder, manifest, "rendering views from a map (simulate --map, forecast)")
                # a refreshed map: the newest layer's pixels first, then older layers', then the original imagery
                # (read() takes each pixel from the first dataset that holds it)
                fresh = [lf.tile_path(t) for _, lf, lm in reversed(open_layers(folder, manifest)) for t in lm.tiles]
                self._datasets = [rasterio.open(p) for p in [*fresh, *(folder.tile_path(t) for t in manifest.tiles)]]
                self.crs = CRS.from_user_input(manifest.crs)
            else:
                if not self.path.is_file():
                    raise SourceError(f"raster {self.path} does not exist")

                if is_bundle_file(self.path):
                    raise MapFormatError(
                        f"rendering views from a map (simulate --map, forecast) needs a map folder with its tile "
                        f"imagery, not the bundle file {self.path}; use the full map folder, or unpack a bundle "
                        "packed with --tiles full (tilegen unpack)")
                self._datasets = [rasterio.open(self.path)]
                if self._datasets[0].crs is None:
                    raise SourceError(f"raster {self.path} has no CRS")
                self.crs = CRS.from_user_input(self._datasets[0].crs)
        except rasterio.errors.RasterioIOError as exc:
            self.close()
            raise SourceError(f"cannot read {self.path}: {exc}") from exc
        except Exception:
            self.close()
            raise
        ds0 = self._datasets[0]
        self.res = float(abs(ds0.transform.a))
        lefts, bottoms, rights, tops = zip(*(d.bounds for d in self._datasets), strict=True)
        self.bounds = (min(lefts), min(bottoms), max(rights), max(tops))
        cx, cy = (self.bounds[0] + self.bounds[2]) / 2, (self.bounds[1] + self.bounds[3]) / 2
        lon, lat = transformer(self.crs, WGS84).transform([cx, cx + self.res, cx], [cy, cy, cy + self.res])
        self.center_lonlat = (float(lon[0]), float(lat[0]))
        gx = GEOD.inv(lon[0], lat[0], lon[1], lat[1])[2]
        gy = GEOD.inv(lon[0], lat[0], lon[2], lat[2])[2]
        self.gsd_m = float((gx + gy) / 2)  # metres on the ground per source pixel, near the centre

    def __enter__(self) -> GeoSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for d in self._datasets:
            d.close()
        self._datasets = []

    def read(self, x: np.ndarray, y: np.ndarray, decim: float) -> tuple[np.ndarray, np.ndarray, Affine]:
        """Pixels covering map points ``x, y`` (plus a margin), decimated by ``decim``.

        Returns ``(rgb HxWx3 uint8, valid HxW bool, transform)`` where ``transform`` maps array pixel
        (corner-origin) coordinates to map coordinates.
        """
        pad = 3 * self.res * max(decim, 1.0)
        left, right = float(np.min(x)) - pad, float(np.max(x)) + pad
        bottom, top = float(np.min(y)) - pad, float(np.max(y)) + pad
        step = self.res * decim
        # Output grid aligned to the first dataset's pixel grid (all tiles of a map share it).
        t0 = self._datasets[0].transform
        c0 = math.floor((left - t0.c) / step)
        r0 = math.floor((t0.f - top) / step)
        c1 = math.ceil((right - t0.c) / step)
        r1 = math.ceil((t0.f - bottom) / step)
        out_w, out_h = max(1, c1 - c0), max(1, r1 - r0)
        out_t = Affine(step, 0, t0.c + c0 * step, 0, -step, t0.f - r0 * step)
        rgb = np.zeros((out_h, out_w, 3), np.uint8)
        valid = np.zeros((out_h, out_w), bool)
        ob = (out_t.c, out_t.f - out_h * step, out_t.c + out_w * step, out_t.f)
        for ds in self._datasets:
            b = ds.bounds
            if b.right <= ob[0] or b.left >= ob[2] or b.top <= ob[1] or b.bottom >= ob[3]:
                continue
            # the part of the output grid this dataset covers, in whole output pixels
            oc0 = max(0, math.ceil((b.left - out_t.c) / step - 1e-6))
            oc1 = min(out_w, math.floor((b.right - out_t.c) / step + 1e-6))
            or0 = max(0, math.ceil((out_t.f - b.top) / step - 1e-6))
            or1 = min(out_h, math.floor((out_t.f - b.bottom) / step + 1e-6))
            if oc1 <= oc0 or or1 <= or0:
                continue
            sub_l, sub_t = out_t.c + oc0 * step, out_t.f - or0 * step
            win = Window((sub_l - ds.transform.c) / ds.transform.a, (ds.transform.f - sub_t) / -ds.transform.e,
                         (oc1 - oc0) * step / ds.transform.a, (or1 - or0) * step / -ds.transform.e)
            shape = (or1 - or0, oc1 - oc0)
            resampling = Resampling.average if decim > 1.01 else Resampling.nearest
            try:
                bands = [1, 2, 3] if ds.count >= 3 else [1, 1, 1]
                arr = ds.read(bands, window=win, out_shape=(3, *shape), resampling=resampling)
                mask = ds.read_masks(1, window=win, out_shape=shape, resampling=Resampling.nearest) > 0
            except rasterio.errors.RasterioError as exc:
                raise SourceError(f"cannot read {ds.name}: {exc}") from exc
            if arr.dtype != np.uint8:
                arr = np.clip(arr, 0, 255).astype(np.uint8)
            dst_rgb = rgb[or0:or1, oc0:oc1]
            dst_valid = valid[or0:or1, oc0:oc1]
            take = mask & ~dst_valid
            dst_rgb[take] = np.moveaxis(arr, 0, -1)[take]
            dst_valid |= take
        return rgb, valid, out_t


# ---------------------------------------------------------------------------------------------------------
# Rendering one view
# ---------------------------------------------------------------------------------------------------------


