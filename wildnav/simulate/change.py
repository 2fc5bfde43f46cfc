"""Photos of another season, sun or after change (``wildnav simulate --season --sun-elevation --sun-azimuth
--change``).

* A procedural world (a GeoTIFF written by :func:`wildnav.world.generate_world`: its tags hold the seed and the
  origin) is rendered again in the asked :class:`~wildnav.world.state.WorldState` beside itself
  (``NAME.STATE.tif``, reused when present, and ``NAME.STATE.changes.tif`` with the changed cells): snow, leaf-off
  trees, ripe or ploughed fields, autumn colour, shadows cast from the sun's elevation and azimuth by trees and
  buildings of known height, felled stands, new buildings, a re-routed track.
* Any other raster has no land cover and no heights: it gets only a colour shift of the season
  (:func:`season_shift`: vegetation hues moved, snow-like whitening of bright, unsaturated ground in winter); sun
  and change need a procedural world and are refused for it.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import cv2
import numpy as np
import rasterio

from wildnav.errors import InvalidInputError
from wildnav.world import generate_world
from wildnav.world.generate import changes_path
from wildnav.world.state import WorldState

log = logging.getLogger(__name__)
PROCEDURAL_TAG = "wildnav.world"


def is_procedural(raster: str | Path) -> bool:
    """Whether ``raster`` is a world written by :func:`wildnav.world.generate_world` (its SOFTWARE tag)."""
    try:
        with rasterio.open(raster) as ds:
            return ds.tags().get("SOFTWARE") == PROCEDURAL_TAG
    except rasterio.errors.RasterioIOError:
        return False


def world_in_state(raster: str | Path, state: WorldState, *, progress: bool = False) -> Path:
    """The procedural world ``raster`` rendered in ``state`` (written beside it once, then reused)."""
    raster = Path(raster)
    with rasterio.open(raster) as ds:
        tags = ds.tags()
        if tags.get("SOFTWARE") != PROCEDURAL_TAG:
            raise InvalidInputError(f"{raster} is not a procedural world (wildnav.world): it has no land cover "
                                    "or heights for seasons, shadows and change")  # fmt: skip
        if tags.get("SEASON"):
            raise InvalidInputError(f"{raster} is already a world in another state; give the original world")
        width, height, crs, t = ds.width, ds.height, ds.crs, ds.transform
        overviews = bool(ds.overviews(1))
    try:
        seed = int(tags["SEED"])
        origin = tuple(float(v) for v in tags["ORIGIN_LONLAT"].strip("()").split(","))
        lake = float(tags.get("LAKE_RADIUS_M", 0.0))
    except (KeyError, ValueError) as exc:
        raise InvalidInputError(f"{raster}: its SEED / ORIGIN_LONLAT tags are missing or unreadable") from exc
    out = raster.with_name(f"{raster.stem}.{state.slug()}.tif")
    if out.is_file():  # reused only when it is this world in exactly this state (and, changed, has its mask)
        with rasterio.open(out) as ds:
            have = ds.tags()
            same = (ds.width, ds.height, ds.transform) == (width, height, t) and all(
                have.get(k) == v for k, v in {**state.tags(), "SEED": tags["SEED"],
                                              "ORIGIN_LONLAT": tags["ORIGIN_LONLAT"],
                                              "LAKE_RADIUS_M": tags.get("LAKE_RADIUS_M")}.items())  # fmt: skip
        if same and (state.change <= 0 or changes_path(out).is_file()):
            return out
    log.info("rendering %s in %s", raster.name, state.slug())
    generate_world(out, size_px=(width, height), gsd_m=float(t.a), crs=crs, origin_lonlat=(origin[0], origin[1]),
                   seed=seed, overviews=overviews, progress=progress, state=state, lake_radius_m=lake)  # fmt: skip
    return out


def changed_share(world: Path, crs_xy: tuple[np.ndarray, np.ndarray]) -> float:
    """The share of the ground points ``crs_xy`` (in the world's CRS) that fall in changed cells (0 when the world
    has no change mask)."""
    mask_path = changes_path(world)
    if not mask_path.is_file():
        return 0.0
    with rasterio.open(mask_path) as ds:
        rows, cols = rasterio.transform.rowcol(ds.transform, crs_xy[0], crs_xy[1])
        mask = ds.read(1)
    rows, cols = np.asarray(rows), np.asarray(cols)
    inside = (rows >= 0) & (rows < mask.shape[0]) & (cols >= 0) & (cols < mask.shape[1])
    if not inside.any():
        return 0.0
    return float(mask[rows[inside], cols[inside]].mean())


def season_shift(image: np.ndarray, season: str, valid: np.ndarray | None = None) -> np.ndarray:
    """A season-like colour shift of an RGB photo of any raster (no land cover, no heights: colour only).

    summer: unchanged. autumn: green vegetation turns yellow-orange. spring: vegetation lighter and yellower.
    winter: vegetation greyed and darkened, and bright, unsaturated ground whitened like snow."""
    if season == "summer":
        return image
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV).astype(np.float32)  # H in [0, 180)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    green = np.clip(1.0 - np.abs(h - 50.0) / 25.0, 0, 1) * np.clip(s / 60.0, 0, 1)  # hue 50 = 100 deg
    if season == "autumn":
        h[:] = h * (1 - green) + 18.0 * green
        s[:] = np.minimum(s * (1 + 0.4 * green), 255)
    elif season == "spring":
        h[:] = h * (1 - green) + 38.0 * green
        v[:] = np.minimum(v * (1 + 0.15 * green), 255)
    elif season == "winter":
        s[:] = s * (1 - 0.8 * green)
        v[:] = v * (1 - 0.3 * green)
        snow = np.clip((v - 110.0) / 60.0, 0, 1) * np.clip(1.0 - s / 70.0, 0, 1) * (1 - green)
        v[:] = v * (1 - snow) + 238.0 * snow
        s[:] = s * (1 - snow)
    else:
        raise InvalidInputError(f"unknown season {season!r}")
    out = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)
    if valid is not None:
        out[~valid] = image[~valid]
    return out


def check_state_for(raster: str | Path, state: WorldState) -> bool:
    """Whether ``raster`` is a procedural world; refuse sun and change for one that is not (one clear error)."""
    if not Path(raster).exists():
        raise InvalidInputError(f"{raster} does not exist")
    if is_procedural(raster):
        return True
    default = WorldState()
    if state.sun_elevation_deg != default.sun_elevation_deg or not math.isclose(
            state.sun_azimuth_deg, default.sun_azimuth_deg) or state.change > 0:  # fmt: skip
        raise InvalidInputError(f"--sun-elevation, --sun-azimuth and --change need a procedural world (heights and "
                                f"land cover); {raster} is not one: only --season (a colour shift) applies to it")
    return False
