"""The feature pyramid: which cache levels a map holds, and which one each photo is matched against.

A map built with ``--features aliked`` may hold the base configuration and the levels of
:func:`wildnav.features.registry.feature_levels`: ``aliked`` sees a 1400 px tile at 800 px, ``aliked-400`` at
400 px, ``aliked-native`` at its own 1400 px. ALIKED and DISK are not scale-invariant, and a photo is matched
at its working size: its footprint in the level's feature pixels, capped by the canvas budget
(``max_work_pixels``). One rule, :func:`pick_level`, serves both ends:

* at flight time (:meth:`wildnav.localize.levels.LevelledLocalizer.level_for`) it picks the level of each photo
  from its metadata;
* at build time (:func:`levels_for_flights`) it is run over the flights a map is for (an altitude range and a
  camera, stored in ``map.json``), and only the levels it picks there are built.

The rule: the base level, unless the photo's working long side there is below ``MIN_WORK_SIDE`` (too few
pixels for keypoints: a low flight, a coarse map; then the nearest finer level that gives it ``MIN_WORK_SIDE``)
or its canvas needs more than a ``MAX_LEVEL_SHRINK``-fold shrink (a high flight over a fine map; then the
nearest coarser level that needs less). A photo whose footprint is unknown (no altitude or focal length) is
tried on the base level, then on the others from the finest, until one gives a fix.

A photo without a heading first has its rotations ranked on the next coarser level
(:mod:`wildnav.localize.heading`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from wildnav.camera import camera_preset
from wildnav.errors import InvalidInputError
from wildnav.features.registry import CONFS, feature_levels

#: The working photo's limits (the defaults of :class:`wildnav.localize.ViewConfig`, which reads them from here):
#: its GSD as a multiple of the tile features', its long side, and its rotated canvas (px, black corners included).
GSD_FACTOR = 1.0
MAX_WORK_SIDE = 1024
MAX_WORK_PIXELS = 160_000

#: The largest shrink of the working photo below the features' ground scale that a level accepts before the
#: next coarser one is used. Measured on ontario-rural built at 0.13 m (bench/RESULTS.md "real"): 120 m views,
#: shrunk 1.6-2.3x on the base level, were fixed 20 of 20 there; 220 m views, shrunk ~3x, 4 of 10 (10 of 10 on
#: the coarse level). Below 2.5 the base level's finer features are kept.
MAX_LEVEL_SHRINK = 2.5

#: The smallest working long side (px; the photo's footprint in the level's feature pixels) before the next
#: finer level is used. Measured on bench_real before the rule (bench/RESULTS.md "real", every view matched on
#: the base level): views at 159-300 px were fixed 33 of 44 (low: 40 m over 0.15 m, 215 px, 7 of 10;
#: colorado-forest native and degraded, 159-300 px, 13 of 20); views at 320-922 px, 66 of 66 (native maps of
#: ontario, hyderabad, changhua; every fine map). 320 px is also about the side the canvas budget leaves a 4:3
#: photo turned 45 deg (323 of 1024 px).
MIN_WORK_SIDE = 320.0

#: The flights a map is built for when ``tilegen build`` is not told (``--altitude``, ``--camera``): typical
#: mapping and survey heights with a typical drone camera (4:3, 84 deg diagonal: DJI Mavic 3, Phantom 4).
DEFAULT_ALTITUDE_M = (40.0, 150.0)
DEFAULT_CAMERA = "mavic3"
_BUILD_ROTATIONS_DEG = tuple(range(0, 50, 5))  # the canvas cap over headings (symmetric about 45 deg)


class CanvasLimits(Protocol):
    """What :func:`pick_level` reads of a configuration (a :class:`WorkCanvas`, a ``ViewConfig`` or a
    ``LocalizerConfig``)."""

    gsd_factor: float
    max_work_side: int
    max_work_pixels: int


@dataclass(frozen=True)
class WorkCanvas:
    """The working photo's limits at their defaults (what a map is planned with when no localizer is given)."""

    gsd_factor: float = GSD_FACTOR
    max_work_side: int = MAX_WORK_SIDE
    max_work_pixels: int = MAX_WORK_PIXELS


def canvas_scale_cap(width: int, height: int, rotation_deg: float, max_pixels: int) -> float:
    """The largest scale at which a ``width`` x ``height`` photo rotated by ``rotation_deg`` fits a canvas of
    ``max_pixels`` (the extractor's cost grows with the canvas, black corners included); inf when no cap."""
    if max_pixels <= 0:
        return math.inf
    t = math.radians(rotation_deg)
    c, s = abs(math.cos(t)), abs(math.sin(t))
    return math.sqrt(max_pixels / ((width * c + height * s) * (width * s + height * c)))


def pick_level(
    photo_gsd_m: float,
    photo_size: tuple[int, int],
    rotation_deg: float,
    feature_gsds_m: Sequence[float],
    base: int,
    config: CanvasLimits | None = None,
) -> int:
    """The index into ``feature_gsds_m`` (each level's feature GSD, finest first) of the level a photo of
    ``photo_size`` (width, height) px and ``photo_gsd_m`` ground metres per pixel is matched on, its canvas
    rotated by ``rotation_deg``; ``base`` is the base level's index. The module docstring states the rule."""
    cfg = config or WorkCanvas()
    w0, h0 = photo_size
    long_side = max(w0, h0)
    cap = min(canvas_scale_cap(w0, h0, rotation_deg, cfg.max_work_pixels), cfg.max_work_side / long_side)
    too_big = cap * long_side * MAX_LEVEL_SHRINK  # working sides beyond this need more than the allowed shrink
    sides = [photo_gsd_m / (f * cfg.gsd_factor) * long_side for f in feature_gsds_m]  # uncapped working sides
    if sides[base] > too_big:  # coarser, until the shrink is allowed (else the coarsest)
        return next((i for i in range(base + 1, len(sides)) if sides[i] <= too_big), len(sides) - 1)
    pick = base
    for i in range(base - 1, -1, -1):  # finer while the working photo is too small (never beyond the shrink)
        if sides[pick] >= MIN_WORK_SIDE or sides[i] > too_big:
            break
        pick = i
    return pick


def level_feature_gsd_m(name: str, map_gsd_m: float, tile_size: tuple[int, int]) -> float:
    """Ground size of one feature pixel of level ``name`` on a map of ``map_gsd_m`` with tiles of ``tile_size``
    (what :attr:`wildnav.localize.Localizer.feature_gsd_m` gives at flight time)."""
    max_side = int(CONFS[name].get("max_side", 0) or 0)
    long_tile = max(tile_size)
    return map_gsd_m * (long_tile / max_side if 0 < max_side < long_tile else 1.0)


def parse_altitude_range(text: str) -> tuple[float, float]:
    """``"40-150"`` -> (40.0, 150.0); ``"120"`` -> (120.0, 120.0). Heights above ground, metres."""
    parts = [p.strip() for p in text.split("-")]
    try:
        lo, hi = (float(parts[0]), float(parts[-1])) if len(parts) in (1, 2) else (math.nan, math.nan)
    except ValueError:
        lo = hi = math.nan
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise InvalidInputError(f"--altitude must be LOW-HIGH metres above ground (0 < LOW <= HIGH), got {text!r}")
    return lo, hi


def levels_for_flights(
    base: str,
    map_gsd_m: float,
    tile_size: tuple[int, int],
    altitude_m: tuple[float, float] = DEFAULT_ALTITUDE_M,
    camera: str = DEFAULT_CAMERA,
    config: CanvasLimits | None = None,
) -> list[str]:
    """The cache levels of ``base`` a map needs for nadir photos taken from ``altitude_m`` (low, high; metres
    above ground) with the camera preset ``camera`` (:data:`wildnav.camera.CAMERA_PRESETS`): ``base`` first (it
    also serves photos of unknown footprint), then every level :func:`pick_level` picks for such a photo at
    some height of the range and some heading; the levels the map would never use are left out."""
    candidates = feature_levels(base, max(tile_size), fine=True)
    if len(candidates) == 1:
        return candidates
    gsds = {name: level_feature_gsd_m(name, map_gsd_m, tile_size) for name in candidates}
    order = sorted(candidates, key=lambda n: gsds[n])  # finest first
    cam = camera_preset(camera)
    lo, hi = altitude_m
    picked = {base}
    for alt in np.linspace(lo, hi, max(2, math.ceil(hi - lo) + 1)):  # every metre: the pick is monotone in height
        for rot in _BUILD_ROTATIONS_DEG:
            i = pick_level(cam.nadir_gsd_m(float(alt)), (cam.width, cam.height), float(rot), [gsds[n] for n in order],
                           order.index(base), config)  # fmt: skip
            picked.add(order[i])
    return [name for name in candidates if name in picked]


def map_levels(manifest: Any, base: str) -> list[str]:
    """The levels of ``base`` that ``tilegen build`` writes for the map of ``manifest``: by
    :func:`levels_for_flights` over the flights stored in its settings (``levels``: the altitude range and
    camera it was built for; the defaults for a map built before), or the explicit list stored there."""
    stored = (manifest.settings or {}).get("levels") or {}
    if stored.get("names") and stored.get("base") == base:
        return list(stored["names"])
    if len(feature_levels(base, fine=True)) == 1:  # no pyramid (sift, or a level itself: aliked-native)
        return [base]
    return levels_for_flights(
        base, manifest.gsd_m, (manifest.tile_width, manifest.tile_height),
        tuple(stored.get("altitude_m") or DEFAULT_ALTITUDE_M), str(stored.get("camera") or DEFAULT_CAMERA),
    )  # fmt: skip


def level_names(manifest: Any, base: str) -> list[str]:
    """The levels of ``base`` whose caches the map's manifest records (``base`` first, then the others)."""
    return [name for i, name in enumerate(feature_levels(base, fine=True)) if i == 0 or name in manifest.features]
