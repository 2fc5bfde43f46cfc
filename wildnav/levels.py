"""The feature pyramid at flight time: each photo is matched against the cache level it can be seen at.

A map built with ``--features aliked`` holds the base configuration and its coarser levels
(:func:`wildnav.features.registry.feature_levels`: ``aliked`` sees a 1400 px tile at 800 px, ``aliked-400`` at
400 px). ALIKED and DISK are not scale-invariant, and the working photo is seen at the features' ground scale
only while its rotated canvas fits ``max_work_pixels``: beyond that (a fine map, a wide lens, a high flight)
the canvas cap shows it coarser than the features, and the match fails. The rule (:meth:`LevelledLocalizer.
level_for`): the finest level at which the photo's expected canvas needs at most a ``MAX_LEVEL_SHRINK``-fold
shrink; else the coarsest. A photo whose footprint is unknown (no altitude or focal length) is tried on the
base level, then on the others from the finest, until one gives a fix. An opt-in ``<name>-native`` level (the
tiles' own pixels) serves photos whose footprint is small next to the base level's feature scale. A photo
without a heading first has its rotations ranked on the next coarser level (:mod:`wildnav.localize.heading`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from wildnav.localize import LocalizationResult, Localizer, Prior, canvas_scale_cap
from wildnav.localize.heading import HEADING_CANDIDATES, rank_rotations, with_heading
from wildnav.metadata import PhotoMetadata

#: The largest shrink of the working photo below the features' ground scale that a level accepts before the
#: next coarser one is used. Measured on ontario-rural built at 0.13 m (bench/RESULTS.md "real"): 120 m views,
#: shrunk 1.6-2.3x on the base level, were fixed 20 of 20 there; 220 m views, shrunk ~3x, 4 of 10 (10 of 10 on
#: the coarse level). Below 2.5 the base level's finer features are kept.
MAX_LEVEL_SHRINK = 2.5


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
        cfg = base.config
        heading = meta.heading_deg if meta is not None else None
        rotation = heading if heading is not None else 45.0  # unknown: the widest canvas of the search
        cap = min(canvas_scale_cap(w0, h0, rotation, cfg.max_work_pixels), cfg.max_work_side / max(w0, h0))
        for level in self.levels:
            wanted = ground_gsd / (level.feature_gsd_m * cfg.gsd_factor)
            if wanted <= cap * MAX_LEVEL_SHRINK:
                return level
        return self.levels[-1]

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
        if isinstance(image_or_path, (str, Path)):
            from wildnav.errors import ImageReadError
            from wildnav.photos import load_photo

            try:
                image, file_meta = load_photo(image_or_path, min_long_side=self.base.decode_long_side)
            except ImageReadError:  # the base level answers with its no_fix:unreadable_image
                return self.base.localize(image_or_path, metadata, prior, filename=filename)
            metadata = metadata or file_meta
            filename = filename or Path(image_or_path).name
        else:
            image = np.asarray(image_or_path)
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
