"""A keypoint-density overview of a map: where the map is featureless, a mission planner wants to see it."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from wildnav.atomic import atomic_path
from wildnav.errors import CacheCorruptError, InvalidInputError
from wildnav.features.cache import load_cache_file
from wildnav.mapformat import MapFolder, MapManifest

log = logging.getLogger(__name__)

CELL_PX = 100  # density is keypoints per CELL_PX x CELL_PX tile pixels


def _apply(aff, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (x, y) -> map coordinates through an affine transform."""
    return aff.a * x + aff.b * y + aff.c, aff.d * x + aff.e * y + aff.f


def _valid_cells(folder: MapFolder, tile, shape: tuple[int, int]) -> np.ndarray:
    """Which density cells of a tile hold mostly valid pixels (from its decimated mask; all when unreadable)."""
    if tile.valid_fraction >= 1.0:
        return np.ones(shape, bool)
    try:
        import rasterio

        with rasterio.open(folder.tile_path(tile)) as ds:
            mask = ds.dataset_mask(out_shape=shape, resampling=rasterio.enums.Resampling.average)
        return mask >= 128
    except Exception:  # a tile that cannot be read is reported elsewhere; do not hide its cells
        return np.ones(shape, bool)


def density_grid(
    folder: MapFolder, manifest: MapManifest, conf: str, cell_px: int = CELL_PX
) -> tuple[np.ndarray, tuple[float, float, float, float], list[str]]:
    """Keypoints per ``cell_px``² tile pixels on a map-CRS grid, averaged over overlapping tiles.

    Returns (grid (rows, cols) float, NaN where no cached tile covers; extent (left, right, bottom, top) in map
    units; ids of tiles without a readable cache).
    """
    if not manifest.tiles:
        raise InvalidInputError(f"map {folder.root} has no tiles")
    bounds = np.array([t.bounds() for t in manifest.tiles])
    left, bottom = bounds[:, 0].min(), bounds[:, 1].min()
    right, top = bounds[:, 2].max(), bounds[:, 3].max()
    cell = cell_px * max(abs(manifest.tiles[0].transform[0]), 1e-12)
    cols = max(1, int(np.ceil((right - left) / cell)))
    rows = max(1, int(np.ceil((top - bottom) / cell)))
    counts = np.zeros((rows, cols), np.float64)
    coverage = np.zeros((rows, cols), np.float64)
    missing: list[str] = []
    for tile in manifest.tiles:
        path = folder.cache_path(conf, tile.id)
        try:
            feats, _ = load_cache_file(path)
        except (FileNotFoundError, CacheCorruptError):
            missing.append(tile.id)
            continue
        aff = tile.affine
        # coverage: the tile's cells with valid (not nodata) pixels, sampled at cell centres of its pixel grid
        gx, gy = np.meshgrid(np.arange(cell_px / 2, tile.width, cell_px), np.arange(cell_px / 2, tile.height, cell_px))
        valid = _valid_cells(folder, tile, gx.shape)
        gx, gy = gx[valid], gy[valid]
        cx, cy = _apply(aff, gx.ravel(), gy.ravel())
        ci = np.clip(((np.asarray(cx) - left) / cell).astype(int), 0, cols - 1)
        ri = np.clip(((top - np.asarray(cy)) / cell).astype(int), 0, rows - 1)
        np.add.at(coverage, (ri, ci), 1.0)
        if len(feats):
            mx, my = _apply(aff, feats.keypoints[:, 0].astype(np.float64), feats.keypoints[:, 1].astype(np.float64))
            ki = np.clip(((np.asarray(mx) - left) / cell).astype(int), 0, cols - 1)
            kr = np.clip(((top - np.asarray(my)) / cell).astype(int), 0, rows - 1)
            np.add.at(counts, (kr, ki), 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        grid = np.where(coverage > 0, counts / np.maximum(coverage, 1), np.nan)
    return grid, (left, right, bottom, top), missing


def keypoint_density_png(folder: MapFolder, manifest: MapManifest, conf: str, out_png: str | Path) -> Path:
    """Write a PNG of ``conf``'s keypoint density over the map (tiles without caches outlined red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    grid, (left, right, bottom, top), missing = density_grid(folder, manifest, conf)
    out_png = Path(out_png)
    fig, ax = plt.subplots(figsize=(8, 8 * max(0.3, min(3.0, (top - bottom) / max(right - left, 1e-9)))), dpi=110)
    cmap = matplotlib.colormaps["magma"].with_extremes(bad="#9a9a9a")
    im = ax.imshow(np.ma.masked_invalid(grid), extent=(left, right, bottom, top), origin="upper", cmap=cmap,
                   vmin=0, interpolation="nearest")
    fig.colorbar(im, ax=ax, shrink=0.8, label=f"keypoints per {CELL_PX}x{CELL_PX} tile px")
    for tile in manifest.tiles:
        x0, y0, x1, y1 = tile.bounds()
        bad = tile.id in missing
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=1.5 if bad else 0.4,
                               ec="red" if bad else "white", alpha=0.9 if bad else 0.35))
    total = sum(t.keypoints.get(conf, 0) for t in manifest.tiles)
    ax.set_title(f"{manifest.name}: {conf} keypoint density ({total} keypoints, {len(missing)} tile(s) uncached; "
                 "grey: no imagery)", fontsize=10)
    ax.set_xlabel(f"easting ({manifest.crs if len(manifest.crs) < 20 else 'map CRS'})")
    ax.set_ylabel("northing")
    ax.ticklabel_format(useOffset=False, style="plain")
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    log.info("wrote %s", out_png)
    return out_png
