"""Localizability forecast: where on a map will a drone be able to localize, before it takes off?

Views are simulated on a regular grid over the map, from the map's own tiles (a refreshed map's freshest layer
where it has pixels: :class:`wildnav.simulate.GeoSource`; so the forecast is an upper bound for imagery of that
date; ``photometric="strong"`` imitates another day), each is localized with the
map's cached features exactly as ``wildnav run`` does, and the outcome is written as

* a GeoTIFF in the map's CRS, one pixel per grid point, bands ``fix_rate``, ``error_m``, ``confidence``
  (float32, NaN where no view was possible),
* a PNG heat map over the map's imagery,
* a per-tile CSV (:data:`TILE_COLUMNS`) and a per-point CSV (:data:`POINT_COLUMNS`).

The run is bounded: at most ``max_points`` grid points (the spacing grows to fit) and an optional time limit.
"""

from __future__ import annotations

import csv
import logging
import math
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
from affine import Affine

from wildnav.atomic import atomic_open, atomic_path
from wildnav.errors import InvalidInputError, MapFormatError
from wildnav.exif_writer import DroneTags, write_drone_jpeg
from wildnav.geo import WGS84, distance_m, pixel_to_map, transformer
from wildnav.localize import localize_file, single_localizer
from wildnav.mapformat import MapFolder, open_map, require_full_imagery
from wildnav.photometric import LEVELS, apply_photometric, draw_params
from wildnav.simulate import CAMERA_IDENTITY, FLIGHT_START, GeoSource, ViewPose, render_view, resolve_camera

log = logging.getLogger(__name__)

BANDS = ("fix_rate", "error_m", "confidence")
POINT_COLUMNS = ("row", "col", "latitude", "longitude", "heading_deg", "valid_fraction", "status", "fix",
                 "error_m", "confidence", "tile", "time_s")
TILE_COLUMNS = ("tile", "row", "col", "points", "fixes", "fix_rate", "median_error_m", "max_error_m",
                "wrong_fixes", "mean_confidence", "keypoints")
WRONG_FIX_M = 50.0
MIN_VALID_FRACTION = 0.6


@dataclass
class ForecastPoint:
    row: int
    col: int
    latitude: float
    longitude: float
    heading_deg: float
    valid_fraction: float
    status: str = "skipped"
    error_m: float | None = None
    confidence: float = 0.0
    tile: str | None = None
    time_s: float = 0.0

    @property
    def fix(self) -> bool:
        return self.status == "fix"


@dataclass
class ForecastReport:
    tif: Path
    png: Path | None
    tiles_csv: Path
    points_csv: Path
    points: list[ForecastPoint]
    spacing_m: float
    seconds_per_point: float
    total_s: float
    grid_shape: tuple[int, int]
    notes: list[str] = field(default_factory=list)

    @property
    def evaluated(self) -> list[ForecastPoint]:
        return [p for p in self.points if p.status != "skipped"]

    @property
    def fix_rate(self) -> float:
        ev = self.evaluated
        return sum(p.fix for p in ev) / len(ev) if ev else float("nan")


def _grid(source: GeoSource, spacing_m: float, max_points: int) -> tuple[Affine, int, int, float, list[str]]:
    """A raster grid (in the source CRS) of view positions covering the map, at most ``max_points`` cells."""
    notes: list[str] = []
    units_per_m = source.res / source.gsd_m
    left, bottom, right, top = source.bounds
    w_m, h_m = (right - left) / units_per_m, (top - bottom) / units_per_m
    spacing = spacing_m
    while True:
        cols, rows = max(1, math.floor(w_m / spacing)), max(1, math.floor(h_m / spacing))
        if rows * cols <= max_points:
            break
        spacing *= 1.1
    if spacing != spacing_m:
        notes.append(f"spacing raised from {spacing_m:g} m to {spacing:.0f} m to stay within {max_points} points")
    step = spacing * units_per_m
    x0 = (left + right) / 2 - cols * step / 2
    y0 = (top + bottom) / 2 + rows * step / 2
    return Affine(step, 0, x0, 0, -step, y0), rows, cols, spacing, notes


def run_forecast(
    map_dir: str | Path,
    out_tif: str | Path,
    *,
    spacing_m: float = 50.0,
    altitude_m: float = 120.0,
    photometric: str = "strong",
    camera: str = "h20t",
    width: int = 1024,
    heading_noise_deg: float = 5.0,
    tilt_noise_deg: float = 2.5,
    extractor: str | None = None,
    max_points: int = 400,
    time_limit_s: float | None = None,
    seed: int = 0,
    png: bool = True,
    localizer: Any = None,
    progress: bool = False,
    on_point: Callable[[ForecastPoint], None] | None = None,
) -> ForecastReport:
    """Simulate and localize one view per grid point; write the GeoTIFF, PNG and CSVs next to ``out_tif``."""

    if photometric not in LEVELS:
        raise InvalidInputError(f"--photometric must be one of {', '.join(LEVELS)}, got {photometric!r}")
    if spacing_m <= 0:
        raise InvalidInputError(f"--spacing must be positive, got {spacing_m}")
    if max_points < 1:
        raise InvalidInputError(f"--max-points must be >= 1, got {max_points}")
    out_tif = Path(out_tif)
    if out_tif.suffix.lower() not in (".tif", ".tiff"):
        raise InvalidInputError(f"--out must be a .tif file, got {out_tif}")
    folder = open_map(map_dir)
    manifest = folder.load()
    require_full_imagery(folder, manifest, "wildnav forecast")
    if extractor is None:
        if not manifest.features:
            raise MapFormatError(f"map {map_dir} has no feature caches; build it with --features aliked")
        extractor = next(iter(manifest.features))
    cam = resolve_camera(camera, width)
    make, model, focal_mm = CAMERA_IDENTITY[camera]
    focal_35 = round(cam.fx / math.hypot(cam.width, cam.height) * math.hypot(36.0, 24.0))
    t_start = time.perf_counter()
    if localizer is None:
        localizer = single_localizer(folder.root, extractor)
    points: list[ForecastPoint] = []
    with GeoSource(folder.root) as source:
        transform, rows, cols, spacing, notes = _grid(source, spacing_m, max_points)
        to_ll = transformer(source.crs, WGS84)
        rng = np.random.default_rng(seed)
        for r in range(rows):
            for c in range(cols):
                x, y = pixel_to_map(transform, c + 0.5, r + 0.5)
                lon, lat = to_ll.transform(x, y)
                points.append(ForecastPoint(r, c, float(lat), float(lon), float(rng.uniform(0, 360)), 0.0))
        it: Any = points
        if progress:
            from tqdm import tqdm

            it = tqdm(points, unit="point", desc="forecast")
        t_loop = time.perf_counter()
        n_done = 0
        with tempfile.TemporaryDirectory(prefix="wildnav-forecast-") as tmp:
            for i, p in enumerate(it):
                if time_limit_s is not None and time.perf_counter() - t_start > time_limit_s:
                    notes.append(f"time limit of {time_limit_s:g} s reached after {n_done} points; the rest is NaN")
                    break
                prng = np.random.default_rng([seed, i, 11])
                pitch = -90.0 + float(prng.normal(0, tilt_noise_deg)) if tilt_noise_deg else -90.0
                roll = float(prng.normal(0, tilt_noise_deg)) if tilt_noise_deg else 0.0
                view = ViewPose(p.longitude, p.latitude, altitude_m, p.heading_deg, pitch, roll)
                t0 = time.perf_counter()
                try:
                    rendered = render_view(source, cam, view)
                except InvalidInputError as exc:
                    log.warning("grid point %d,%d skipped: %s", p.row, p.col, exc)
                    continue
                p.valid_fraction = float(rendered.valid.mean())
                if p.valid_fraction < MIN_VALID_FRACTION:
                    continue
                params = draw_params(photometric, prng)
                image = apply_photometric(rendered.image, params, rendered.valid)
                rec_heading = p.heading_deg + float(prng.normal(0, heading_noise_deg))
                tags = DroneTags(make, model, focal_mm, focal_35, FLIGHT_START, rec_heading, -90.0, 0.0, rec_heading,
                                 0.0, 0.0, altitude_m, altitude_m + 25.0)
                photo = Path(tmp) / f"point_{i:05d}.JPG"
                write_drone_jpeg(photo, image, tags, params.jpeg_quality)
                res = localize_file(localizer, photo)
                p.time_s = time.perf_counter() - t0
                p.status, p.confidence, p.tile = res.status, float(res.confidence), res.tile
                if res.is_fix and res.latitude is not None and res.longitude is not None:
                    p.error_m = distance_m(res.longitude, res.latitude, p.longitude, p.latitude)
                photo.unlink(missing_ok=True)
                n_done += 1
                if on_point is not None:
                    on_point(p)
        loop_s = time.perf_counter() - t_loop
    total = time.perf_counter() - t_start
    per_point = loop_s / n_done if n_done else float("nan")
    _write_tif(out_tif, transform, rows, cols, source.crs, points)
    stem = out_tif.with_suffix("")
    points_csv = _write_points(Path(f"{stem}_points.csv"), points)
    tiles_csv = _write_tiles(Path(f"{stem}_tiles.csv"), manifest, points, extractor)
    png_path = _write_png(Path(f"{stem}.png"), folder, transform, rows, cols, points) if png else None
    log.info("forecast: %d points in %.1f s (%.2f s/point)", n_done, total, per_point)
    return ForecastReport(out_tif, png_path, tiles_csv, points_csv, points, spacing, per_point, total, (rows, cols),
                          notes)


def _bands(rows: int, cols: int, points: list[ForecastPoint]) -> np.ndarray:
    arr = np.full((len(BANDS), rows, cols), np.nan, np.float32)
    for p in points:
        if p.status == "skipped":
            continue
        arr[0, p.row, p.col] = 1.0 if p.fix else 0.0
        if p.error_m is not None:
            arr[1, p.row, p.col] = p.error_m
        arr[2, p.row, p.col] = p.confidence
    return arr


def _write_tif(path: Path, transform: Affine, rows: int, cols: int, crs: Any, points: list[ForecastPoint]) -> None:
    arr = _bands(rows, cols, points)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, rasterio.open(
        tmp, "w", driver="GTiff", width=cols, height=rows, count=len(BANDS), dtype="float32", crs=crs,
        transform=transform, nodata=float("nan"), compress="deflate",
    ) as dst:
        dst.write(arr)
        for i, name in enumerate(BANDS, start=1):
            dst.set_band_description(i, name)
        dst.update_tags(SOFTWARE="wildnav forecast", BANDS=",".join(BANDS))


def _write_points(path: Path, points: list[ForecastPoint]) -> Path:
    with atomic_open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(POINT_COLUMNS)
        for p in points:
            w.writerow([p.row, p.col, f"{p.latitude:.8f}", f"{p.longitude:.8f}", f"{p.heading_deg:.1f}",
                        f"{p.valid_fraction:.3f}", p.status, int(p.fix),
                        "" if p.error_m is None else f"{p.error_m:.2f}", f"{p.confidence:.3f}", p.tile or "",
                        f"{p.time_s:.3f}"])
    return path


def _write_tiles(path: Path, manifest: Any, points: list[ForecastPoint], extractor: str) -> Path:
    """Per tile: the grid points whose nadir is nearest to that tile's centre."""
    crs = manifest.pyproj_crs
    fwd = transformer(WGS84, crs)
    centres = np.array([[(t.bounds()[0] + t.bounds()[2]) / 2, (t.bounds()[1] + t.bounds()[3]) / 2]
                        for t in manifest.tiles])
    groups: dict[str, list[ForecastPoint]] = {t.id: [] for t in manifest.tiles}
    for p in points:
        if p.status == "skipped":
            continue
        x, y = fwd.transform(p.longitude, p.latitude)
        groups[manifest.tiles[int(np.argmin(np.hypot(centres[:, 0] - x, centres[:, 1] - y)))].id].append(p)
    with atomic_open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(TILE_COLUMNS)
        for t in manifest.tiles:
            ps = groups[t.id]
            errs = [p.error_m for p in ps if p.error_m is not None]
            fixes = sum(p.fix for p in ps)
            w.writerow([t.id, t.row, t.col, len(ps), fixes, f"{fixes / len(ps):.3f}" if ps else "",
                        f"{statistics.median(errs):.2f}" if errs else "", f"{max(errs):.2f}" if errs else "",
                        sum(e > WRONG_FIX_M for e in errs),
                        f"{statistics.fmean(p.confidence for p in ps):.3f}" if ps else "",
                        t.keypoints.get(extractor, "")])
    return path


def _write_png(path: Path, folder: MapFolder, transform: Affine, rows: int, cols: int,
               points: list[ForecastPoint]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arr = _bands(rows, cols, points)
    left, top = transform.c, transform.f
    right, bottom = left + cols * transform.a, top + rows * transform.e
    extent = (left, right, bottom, top)
    # background: the map's imagery, decimated
    with GeoSource(folder.root) as src:
        decim = max(1.0, max(src.bounds[2] - src.bounds[0], src.bounds[3] - src.bounds[1]) / src.res / 1000)
        bx = np.array([src.bounds[0], src.bounds[2]])
        by = np.array([src.bounds[1], src.bounds[3]])
        rgb, _, bt = src.read(bx, by, decim)
        bg_extent = (bt.c, bt.c + rgb.shape[1] * bt.a, bt.f + rgb.shape[0] * bt.e, bt.f)
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5), constrained_layout=True)
    err = arr[1]
    panels = ((axes[0], arr[0], "fix rate (1 = localized)", "RdYlGn", 0.0, 1.0),
              (axes[1], err, "error of fixes (m)", "viridis_r", 0.0, float(np.nanmax(err)) if np.isfinite(err).any()
               else 1.0))
    for ax, data, title, cmap, vmin, vmax in panels:
        ax.imshow(rgb, extent=bg_extent, interpolation="bilinear")
        im = ax.imshow(np.ma.masked_invalid(data), extent=extent, cmap=cmap, vmin=vmin, vmax=vmax, alpha=0.55,
                       interpolation="nearest")
        fig.colorbar(im, ax=ax, shrink=0.8)
        ax.set_title(title)
        ax.set_xlabel("easting (m)")
        ax.set_ylabel("northing (m)")
        ax.ticklabel_format(useOffset=False, style="plain")
    fix = arr[0][np.isfinite(arr[0])]
    fig.suptitle(f"wildnav localizability forecast: {folder.root.name}  ({fix.size} views, "
                 f"fix rate {fix.mean() * 100 if fix.size else float('nan'):.0f}%)")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path
