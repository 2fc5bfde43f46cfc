"""Figures of a run: track on the map overview, error per photo, error CDF, and per-photo match pictures."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wildnav.atomic import atomic_path
from wildnav.errors import ImageReadError
from wildnav.geo import from_lonlat
from wildnav.localize import LocalizationResult
from wildnav.mapformat import imagery_kind, no_imagery_message, read_tile_rgb
from wildnav.photos import load_photo

log = logging.getLogger(__name__)

MAX_OVERVIEW_TILES = 400
MATCH_HEIGHT = 600


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format=path.suffix.lstrip("."))
    _plt().close(fig)
    return path


def _overview(ax: Any, localizer: Any, max_px: int = 160) -> None:
    """Draw the map's tiles (downsampled; a bundle's previews when it has no GeoTIFFs) in map-CRS coordinates."""

    tiles = localizer.manifest.tiles
    if tiles:  # the whole map in view (imshow alone would leave the axes at the last tile's extent)
        b = np.array([t.bounds() for t in tiles])
        ax.set_xlim(b[:, 0].min(), b[:, 2].max())
        ax.set_ylim(b[:, 1].min(), b[:, 3].max())
        ax.autoscale(False)
    if imagery_kind(localizer.folder, localizer.manifest) == "none":
        log.warning("%s; the track is drawn without it", no_imagery_message(localizer.folder, "the map overview"))
        return
    step = max(1, int(np.ceil(len(tiles) / MAX_OVERVIEW_TILES)))
    for t in tiles[::step]:
        try:
            img, mask = read_tile_rgb(localizer.folder, t, max_side=max_px)
        except (ImageReadError, OSError) as exc:
            log.warning("overview: cannot read tile %s: %s", t.id, exc)
            continue
        rgba = np.concatenate([img, mask.astype(np.uint8)[..., None] * 255], axis=2)
        left, bottom, right, top = t.bounds()  # nodata is transparent, not black
        ax.imshow(rgba, extent=(left, right, bottom, top), interpolation="nearest")


def plot_track(path: Path, results: Sequence[LocalizationResult], localizer: Any) -> Path:
    """Estimated fixes, best guesses and the true track on the map overview."""
    plt = _plt()
    crs = localizer.manifest.crs
    fig, ax = plt.subplots(figsize=(9, 8))
    _overview(ax, localizer)

    def xy(lon: list[float], lat: list[float]) -> tuple[np.ndarray, np.ndarray]:
        if not lon:
            return np.zeros(0), np.zeros(0)
        x, y = from_lonlat(crs, np.array(lon), np.array(lat))
        return np.atleast_1d(x), np.atleast_1d(y)

    truth = [(r.true_longitude, r.true_latitude) for r in results if r.true_latitude is not None]
    if truth:
        tx, ty = xy([t[0] for t in truth], [t[1] for t in truth])
        ax.plot(tx, ty, "-", color="white", lw=3, alpha=0.7)
        ax.plot(tx, ty, ".-", color="tab:green", lw=1.5, ms=5, label="truth")
    fixes = [r for r in results if r.is_fix and r.latitude is not None]
    if fixes:
        fx, fy = xy([r.longitude for r in fixes], [r.latitude for r in fixes])
        ax.plot(fx, fy, "o", color="tab:red", ms=6, mec="white", label="fix")
        for r, x, y in zip(fixes, fx, fy, strict=True):
            if r.true_latitude is not None:
                gx, gy = xy([r.true_longitude], [r.true_latitude])
                ax.plot([x, gx[0]], [y, gy[0]], "-", color="tab:red", lw=0.8)
    guesses = [r for r in results if not r.is_fix and r.guess_latitude is not None]
    if guesses:
        gx, gy = xy([r.guess_longitude for r in guesses], [r.guess_latitude for r in guesses])
        ax.plot(gx, gy, "x", color="tab:orange", ms=6, label="no_fix (best guess)")
    ax.set_title(f"{localizer.manifest.name}: {len(fixes)} fixes of {len(results)} photos")
    ax.set_xlabel(f"easting ({crs})")
    ax.set_ylabel("northing")
    ax.set_aspect("equal")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def plot_errors(path: Path, results: Sequence[LocalizationResult]) -> Path:
    """Error of every photo in capture order; no-fix photos marked at the bottom."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 4))
    idx = np.arange(len(results))
    err = np.array([r.error_m if r.error_m is not None else np.nan for r in results], float)
    conf = np.array([r.confidence for r in results], float)
    ok = np.isfinite(err)
    sc = ax.scatter(idx[ok], err[ok], c=conf[ok], cmap="viridis", vmin=0, vmax=1, s=18, label="fix")
    nofix = [i for i, r in enumerate(results) if not r.is_fix]
    if nofix:
        ax.scatter(nofix, np.zeros(len(nofix)), marker="|", color="tab:red", s=60, label="no fix")
    for level, style in ((10, ":"), (25, "--"), (50, "-")):
        ax.axhline(level, color="grey", ls=style, lw=0.8)
    ax.set_xlabel("photo (capture order)")
    ax.set_ylabel("error (m)")
    ax.set_yscale("symlog", linthresh=10)
    ax.legend(loc="upper right", fontsize=8)
    fig.colorbar(sc, ax=ax, label="confidence")
    return _save(fig, path)


def plot_cdf(path: Path, results: Sequence[LocalizationResult]) -> Path:
    """Share of photos (with truth) localized within a distance; no-fix photos count as never located."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    n = sum(r.true_latitude is not None for r in results)
    err = np.sort([r.error_m for r in results if r.error_m is not None])
    if n and len(err):
        ax.step(np.concatenate([[0], err]), np.arange(len(err) + 1) / n, where="post", color="tab:blue")
    for level in (10, 25, 50):
        ax.axvline(level, color="grey", ls=":", lw=0.8)
    ax.set_xscale("symlog", linthresh=1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("error (m)")
    ax.set_ylabel(f"share of {n} photos")
    ax.set_title("error CDF (no fix = not located)")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def match_picture(photo: np.ndarray, tile: np.ndarray, result: LocalizationResult, max_lines: int = 150) -> np.ndarray:
    """Photo | tile side by side (RGB), with the projected footprint polygon and the inlier matches drawn."""
    d = result.detail
    scale = MATCH_HEIGHT / photo.shape[0]
    p_small = cv2.resize(photo, (max(1, round(photo.shape[1] * scale)), MATCH_HEIGHT), interpolation=cv2.INTER_AREA)
    tscale = MATCH_HEIGHT / tile.shape[0]
    t_small = cv2.resize(tile, (max(1, round(tile.shape[1] * tscale)), MATCH_HEIGHT), interpolation=cv2.INTER_AREA)
    canvas = np.concatenate([p_small, t_small], axis=1).copy()
    off = p_small.shape[1]
    color = (40, 220, 40) if result.is_fix else (240, 140, 0)
    if d is not None:
        fp = d.footprint_tile_px * tscale + [off, 0]
        if np.all(np.isfinite(fp)):
            cv2.polylines(canvas, [fp.astype(np.int32).reshape(-1, 1, 2)], True, color, 2, cv2.LINE_AA)
        n = len(d.photo_points)
        pick = np.linspace(0, n - 1, min(n, max_lines)).astype(int) if n else []
        for i in pick:
            a = (d.photo_points[i] * scale).astype(int)
            b = (d.tile_points[i] * tscale + [off, 0]).astype(int)
            cv2.line(canvas, tuple(int(v) for v in a), tuple(int(v) for v in b), (255, 255, 0), 1, cv2.LINE_AA)
            cv2.circle(canvas, tuple(int(v) for v in b), 2, (255, 0, 0), -1)
        nx, ny = d.nadir_tile_px
        if np.isfinite(nx) and np.isfinite(ny):
            cv2.drawMarker(canvas, (int(nx * tscale + off), int(ny * tscale)), (255, 0, 255), cv2.MARKER_CROSS, 18, 2)
    label = f"{result.filename}  {result.status}  conf {result.confidence:.2f}  inliers {result.inliers}"
    if result.error_m is not None:
        label += f"  error {result.error_m:.1f} m"
    # a dark box behind the label (a thicker black copy of the text would not line up: Hershey glyphs advance
    # further with thickness)
    (tw, th), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.6, 1)
    box = canvas[24 - th - 6 : 24 + base + 4, 2 : 14 + tw]
    box[:] = (box * 0.35).astype(canvas.dtype)
    cv2.putText(canvas, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def make_plots(
    out_dir: str | Path, results: Sequence[LocalizationResult], localizer: Any, photo_paths: Sequence[Path]
) -> list[Path]:
    """Write every figure of a run into ``out_dir``; returns the files written."""

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [plot_track(out / "track.png", results, localizer)]
    if any(r.true_latitude is not None for r in results):
        written.append(plot_errors(out / "error_per_photo.png", results))
        written.append(plot_cdf(out / "error_cdf.png", results))
    by_name = {p.name: p for p in photo_paths}
    match_dir = out / "matches"
    if imagery_kind(localizer.folder, localizer.manifest) == "none":
        log.warning("%s: match pictures skipped", no_imagery_message(localizer.folder, "a match picture"))
        return written
    for r in results:
        if r.detail is None or r.tile is None or r.filename not in by_name:
            continue
        try:
            photo, _ = load_photo(by_name[r.filename])
            tile, _ = read_tile_rgb(localizer.folder, localizer.tiles.get(r.detail.tile) or localizer.tiles[r.tile])
        except (ImageReadError, KeyError) as exc:
            log.warning("match picture of %s skipped: %s", r.filename, exc)
            continue
        pic = match_picture(photo, tile, r)
        path = match_dir / f"{Path(r.filename).stem}_match.jpg"
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            cv2.imwrite(str(tmp), cv2.cvtColor(pic, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
        written.append(path)
    return written
