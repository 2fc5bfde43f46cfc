"""The feature pyramid: which cache levels a map holds, and which one each photo is matched against.

A map built with ``--features aliked`` may hold the base configuration and the levels of
:func:`wildnav.features.registry.feature_levels`: ``aliked`` sees a 1400 px tile at 800 px, ``aliked-400`` at
400 px, ``aliked-native`` at its own 1400 px. ALIKED and DISK are not scale-invariant, and a photo is matched
at its working size: its footprint in the level's feature pixels, capped by the canvas budget
(``max_work_pixels``). One rule, :func:`pick_level`, serves both ends:

* at flight time (:meth:`LevelledLocalizer.level_for`) it picks the level of each photo from its metadata;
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
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # the localizer (torch) is imported where it runs: tilegen plans levels without it
    from wildnav.localize import LocalizationResult, Localizer, LocalizerConfig, Prior
    from wildnav.metadata import PhotoMetadata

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


def pick_level(
    photo_gsd_m: float,
    photo_size: tuple[int, int],
    rotation_deg: float,
    feature_gsds_m: Sequence[float],
    base: int,
    config: LocalizerConfig | None = None,
) -> int:
    """The index into ``feature_gsds_m`` (each level's feature GSD, finest first) of the level a photo of
    ``photo_size`` (width, height) px and ``photo_gsd_m`` ground metres per pixel is matched on, its canvas
    rotated by ``rotation_deg``; ``base`` is the base level's index. The module docstring states the rule."""
    from wildnav.localize import LocalizerConfig, canvas_scale_cap

    cfg = config or LocalizerConfig()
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
    from wildnav.features.registry import CONFS

    max_side = int(CONFS[name].get("max_side", 0) or 0)
    long_tile = max(tile_size)
    return map_gsd_m * (long_tile / max_side if 0 < max_side < long_tile else 1.0)


def parse_altitude_range(text: str) -> tuple[float, float]:
    """``"40-150"`` -> (40.0, 150.0); ``"120"`` -> (120.0, 120.0). Heights above ground, metres."""
    from wildnav.errors import InvalidInputError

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
    config: LocalizerConfig | None = None,
) -> list[str]:
    """The cache levels of ``base`` a map needs for nadir photos taken from ``altitude_m`` (low, high; metres
    above ground) with the camera preset ``camera`` (:data:`wildnav.camera.CAMERA_PRESETS`): ``base`` first (it
    also serves photos of unknown footprint), then every level :func:`pick_level` picks for such a photo at
    some height of the range and some heading; the levels the map would never use are left out."""
    from wildnav.camera import camera_preset
    from wildnav.features.registry import feature_levels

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
    from wildnav.features.registry import feature_levels

    stored = (manifest.settings or {}).get("levels") or {}
    if stored.get("names") and stored.get("base") == base:
        return list(stored["names"])
    if len(feature_levels(base, fine=True)) == 1:  # no pyramid (sift, or a level itself: aliked-native)
        return [base]
    return levels_for_flights(
        base, manifest.gsd_m, (manifest.tile_width, manifest.tile_height),
        tuple(stored.get("altitude_m") or DEFAULT_ALTITUDE_M), str(stored.get("camera") or DEFAULT_CAMERA),
    )  # fmt: skip


class LevelledLocalizer:
    """Several :class:`~wildnav.localize.Localizer` s over one map, one per cache level, used as one:
    ``localize`` picks the level per photo; every other attribute is the first (the base) level's."""

    def __init__(self, levels: list[Localizer]) -> None:
        if not levels:
            raise ValueError("a LevelledLocalizer needs at least one level")
        self.base = levels[0]
        self.levels = sorted(levels, key=lambda loc: loc.feature_gsd_m)  # finest first

    def __getattr__(self, name: str) -> Any:
        if name in ("base", "levels"):  # not set yet (unpickling, a failed __init__)
            raise AttributeError(name)
        return getattr(self.base, name)

    def level_for(self, image_shape: tuple[int, ...], meta: PhotoMetadata | None) -> Localizer | None:
        """The level for a photo of ``image_shape`` (rows, cols, ...) with ``meta``; None when its ground
        footprint is unknown (then every level may be needed)."""
        base = self.base
        h0, w0 = int(image_shape[0]), int(image_shape[1])
        ground_gsd = base.ground_gsd_m(w0, h0, meta)
        if ground_gsd is None:
            return None
        heading = meta.heading_deg if meta is not None else None
        rotation = heading if heading is not None else 45.0  # unknown: the widest canvas of the search
        i = pick_level(ground_gsd, (w0, h0), rotation, [lv.feature_gsd_m for lv in self.levels],
                       self.levels.index(base), base.config)  # fmt: skip
        return self.levels[i]

    def localize(
        self,
        image_or_path: np.ndarray | str | Path,
        metadata: PhotoMetadata | None = None,
        prior: Prior | None = None,
        *,
        filename: str | None = None,
    ) -> LocalizationResult:
        """:meth:`Localizer.localize` at the photo's level (while the footprint is unknown: the base level, then
        the others from the finest, until one fixes); ``extra["level"]`` names the cache level used."""
        from wildnav.errors import ImageReadError
        from wildnav.photos import photo_input

        try:
            image, metadata, filename = photo_input(image_or_path, metadata, filename, self.base.decode_long_side)
        except ImageReadError:  # the base level answers with its no_fix:unreadable_image
            return self.base.localize(image_or_path, metadata, prior, filename=filename)
        level = self.level_for(image.shape, metadata)
        if level is not None and metadata is not None and metadata.heading_deg is None:
            found = self._by_heading_presearch(level, image, metadata, prior, filename)
            if found is not None:
                return found
        tried = [level] if level is not None else sorted(self.levels, key=lambda loc: loc is not self.base)
        best: LocalizationResult | None = None
        for loc in tried:
            result = loc.localize(image, metadata, prior, filename=filename)
            result.extra["level"] = loc.extractor.name
            if best is None or (result.is_fix, result.confidence) > (best.is_fix, best.confidence):
                best = result
            if result.is_fix:
                break
        assert best is not None
        return best

    def _by_heading_presearch(
        self, level: Localizer, image: np.ndarray, metadata: PhotoMetadata, prior: Prior | None, filename: str | None
    ) -> LocalizationResult | None:
        """A photo without a heading: its rotations ranked on the next coarser level
        (:func:`wildnav.localize.heading.rank_rotations`), then localized on ``level`` with the best ones as its
        heading; the fix, or None (then the full rotation search runs)."""
        from wildnav.localize.heading import HEADING_CANDIDATES, rank_rotations, with_heading

        i = self.levels.index(level)
        if i + 1 >= len(self.levels) or level.rotation_invariant:
            return None
        t0 = time.perf_counter()
        ranked = rank_rotations(self.levels[i + 1], image, metadata, prior)
        for rotation, score in ranked[:HEADING_CANDIDATES]:
            if score <= 0:
                break
            result = level.localize(image, with_heading(metadata, rotation), prior, filename=filename)
            if result.is_fix:
                result.extra["level"] = level.extractor.name
                coarse = self.levels[i + 1].extractor.name
                result.extra["heading_search"] = f"pre-search on {coarse}: {rotation:.0f} deg"
                result.time_s = time.perf_counter() - t0
                return result
        return None


def level_names(manifest: Any, base: str) -> list[str]:
    """The levels of ``base`` whose caches the map's manifest records (``base`` first, then the others)."""
    from wildnav.features.registry import feature_levels

    return [name for i, name in enumerate(feature_levels(base, fine=True)) if i == 0 or name in manifest.features]
