"""The original wildnav algorithm, for side-by-side benchmarks: re-extract EVERY tile for EVERY photo.

Per photo: read each tile image, extract its features with the same extractor, match the photo against it
with the same matcher, keep the tile with the most matches, fit a homography (as the original, RANSAC on
that tile's matches) and report the position of the photo's nadir point. It gets the same prepared photo
(north-up, scaled to the map GSD) as :class:`wildnav.localize.Localizer`, so that the comparison isolates
what the caches and the ranking save. No acceptance checks, no confidence: the original had none.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wildnav.acceptance import project
from wildnav.camera import nadir_pixel
from wildnav.features.cache import read_tile_image
from wildnav.localize import FIX, LocalizationResult, Localizer
from wildnav.localize.views import camera_for
from wildnav.metadata import PhotoMetadata
from wildnav.photos import load_photo

log = logging.getLogger(__name__)


class BaselineLocalizer:
    """The per-photo, per-tile re-extraction loop of the original wildnav (Gurgu et al. 2022)."""

    def __init__(self, localizer: Localizer, tiles: list[str] | None = None) -> None:
        """``tiles``: only these tile ids (a benchmark measuring the per-tile cost on a subset); default all."""
        # reuse the localizer's map, extractor and view preparation; never its caches
        self.loc = localizer
        self.tile_ids = tiles
        self.extractor = localizer.extractor
        self.matcher = localizer.matcher

    def localize(
        self, image_or_path: np.ndarray | str | Path, metadata: PhotoMetadata | None = None, *, filename: str = "photo"
    ) -> LocalizationResult:

        t0 = time.perf_counter()
        if isinstance(image_or_path, (str, Path)):
            image, file_meta = load_photo(image_or_path)
            metadata = metadata or file_meta
            filename = Path(image_or_path).name
        else:
            image = image_or_path
        h0, w0 = image.shape[:2]
        views = self.loc.plan_views(image, metadata)
        view = views[0]
        photo = self.loc.extract_view(view)
        best: tuple[int, Any, Any, Any] | None = None
        tiles = [t for t in self.loc.manifest.tiles if self.tile_ids is None or t.id in self.tile_ids]
        for tile in tiles:
            rgb, valid = read_tile_image(self.loc.folder, tile)
            feats = self.extractor.extract(rgb, mask=None if valid.all() else valid)
            m = self.matcher.match(photo, feats)
            if best is None or len(m) > best[0]:
                best = (len(m), tile, feats, m)
        res = LocalizationResult(filename, "no_fix:few_matches")
        if best is None or best[0] < 4:
            res.time_s = time.perf_counter() - t0
            return res
        n, tile, feats, m = best
        p0 = photo.keypoints[m.indices[:, 0]].astype(np.float64)
        p1 = feats.keypoints[m.indices[:, 1]].astype(np.float64)
        h, mask = cv2.findHomography(p0, p1, cv2.RANSAC, 5.0)
        res.tile, res.matches = tile.id, n
        if h is None:
            res.status = "no_fix:degenerate_homography"
        else:
            cam = camera_for(metadata, w0, h0)
            nadir = (
                nadir_pixel(cam, metadata.camera_pitch_deg, metadata.camera_roll_deg)
                if cam is not None and metadata is not None
                else (w0 / 2.0, h0 / 2.0)
            )
            pt = project(h @ view.affine, np.array([nadir]))[0]
            lon, lat = tile.pixel_to_lonlat(pt[0], pt[1])
            res.status, res.inliers = FIX, int(mask.sum()) if mask is not None else 0
            res.longitude, res.latitude = float(lon), float(lat)
            res.guess_longitude, res.guess_latitude = res.longitude, res.latitude
            res.confidence = 1.0
        res.time_s = time.perf_counter() - t0
        res.extra["tiles_processed"] = len(tiles)
        return res
