"""The pyramid at flight time: several cache levels of one map used as one localizer.

:class:`LevelledLocalizer` matches each photo on the level :func:`wildnav.features.pyramid.pick_level` picks from
its metadata (the rule and its measurements are in :mod:`wildnav.features.pyramid`). A photo whose footprint is
unknown is tried on the base level, then on the others from the finest, until one gives a fix; a photo without a
heading first has its rotations ranked on the next coarser level (:mod:`wildnav.localize.heading`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from wildnav.errors import ImageReadError
from wildnav.features.pyramid import pick_level
from wildnav.localize.base import PhotoLocalizer
from wildnav.localize.heading import HEADING_CANDIDATES, rank_rotations
from wildnav.localize.localizer import Localizer
from wildnav.localize.result import LocalizationResult, Prior, unreadable_result
from wildnav.localize.work import PhotoWork
from wildnav.metadata import PhotoMetadata
from wildnav.photos import photo_input


class LevelledLocalizer(PhotoLocalizer):
    """Several :class:`~wildnav.localize.Localizer` s over one map, one per cache level, used as one:
    ``localize`` picks the level per photo; the map, tiles, configuration and extractor are the base level's."""

    def __init__(self, levels: list[Localizer]) -> None:
        if not levels:
            raise ValueError("a LevelledLocalizer needs at least one level")
        self.base = levels[0]
        self.levels = sorted(levels, key=lambda loc: loc.feature_gsd_m)  # finest first
        self.folder, self.manifest, self.tiles = self.base.folder, self.base.manifest, self.base.tiles
        self.config, self.extractor, self.load_time_s = self.base.config, self.base.extractor, self.base.load_time_s

    @property
    def decode_long_side(self) -> int:
        """The base level's (every level describes the photo with the base configuration)."""
        return self.base.decode_long_side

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
        try:
            image, metadata, filename = photo_input(image_or_path, metadata, filename, self.base.decode_long_side)
        except ImageReadError as exc:  # a file that does not decode: no_fix:unreadable_image or corrupt_image
            return unreadable_result(filename or Path(str(image_or_path)).name, exc)
        level = self.level_for(image.shape, metadata)
        work = None  # the pre-search's views, rankings and verifications, reused by the full search on its level
        if level is not None and metadata is not None and metadata.heading_deg is None:
            work = PhotoWork()
            found = self._by_heading_presearch(level, image, metadata, prior, filename, work)
            if found is not None:
                return found
        tried = [level] if level is not None else sorted(self.levels, key=lambda loc: loc is not self.base)
        best: LocalizationResult | None = None
        for loc in tried:
            result = loc.localize(image, metadata, prior, filename=filename, work=work if loc is level else None)
            result.extra["level"] = loc.extractor.name
            if best is None or (result.is_fix, result.confidence) > (best.is_fix, best.confidence):
                best = result
            if result.is_fix:
                break
        assert best is not None
        return best

    def _by_heading_presearch(
        self,
        level: Localizer,
        image: np.ndarray,
        metadata: PhotoMetadata,
        prior: Prior | None,
        filename: str | None,
        work: PhotoWork | None = None,
    ) -> LocalizationResult | None:
        """A photo without a heading: its rotations ranked on the next coarser level, or on ``level``'s central
        crops when it is the coarsest (:func:`wildnav.localize.heading.rank_rotations`), then localized on ``level``
        with the best ones as its only rotations, their (view, tile) pairs verified best first across them; the fix,
        or None (then the full rotation search runs, reusing ``work``)."""
        if level.rotation_invariant:
            return None
        i = self.levels.index(level)
        coarse = self.levels[i + 1] if i + 1 < len(self.levels) else level  # the coarsest: its views' centres
        t0 = time.perf_counter()
        ranked = rank_rotations(coarse, image, metadata, prior, crop=coarse is level)
        rotations = [rotation for rotation, score in ranked[:HEADING_CANDIDATES] if score > 0]
        if not rotations:
            return None
        result = level.localize(image, metadata, prior, filename=filename, rotations=rotations, work=work)
        if not result.is_fix:
            return None
        result.extra["level"] = level.extractor.name
        where = coarse.extractor.name + (" (central crops)" if coarse is level else "")
        rotation = result.detail.rotation_deg if result.detail is not None else rotations[0]
        result.extra["heading_search"] = f"pre-search on {where}: {rotation:.0f} deg"
        result.time_s = time.perf_counter() - t0
        return result
