"""What every localizer is: :class:`PhotoLocalizer`, one photo in, a fix or an honest no_fix out.

The localizer of one cache level (:class:`wildnav.localize.Localizer`), the pyramid over several levels
(:class:`wildnav.localize.levels.LevelledLocalizer`) and the chain of extractors
(:class:`wildnav.localize.fallback.FallbackLocalizer`) all implement it; :mod:`wildnav.localize.factory` builds
them.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from wildnav.errors import ImageReadError
from wildnav.localize.config import LocalizerConfig
from wildnav.localize.result import LocalizationResult, Prior, unreadable_result
from wildnav.mapformat import MapFolder, MapManifest, TileRecord
from wildnav.metadata import PhotoMetadata
from wildnav.photos import load_photo


class PhotoLocalizer(ABC):
    """A localizer of photos against one map: the map it reads, and :meth:`localize` / :meth:`localize_file`."""

    folder: MapFolder  # the map (a folder, or a bundle read in place)
    manifest: MapManifest
    tiles: dict[str, TileRecord]  # the tiles it localizes on, by id
    config: LocalizerConfig
    extractor: Any  # the (first, base) extractor: its name is the cache level
    load_time_s: float  # seconds its caches took to load

    @property
    @abstractmethod
    def decode_long_side(self) -> int:
        """The smallest long side a photo may be decoded at."""

    @abstractmethod
    def localize(
        self,
        image_or_path: np.ndarray | str | Path,
        metadata: PhotoMetadata | None = None,
        prior: Prior | None = None,
        *,
        filename: str | None = None,
    ) -> LocalizationResult:
        """Localize one photo (an RGB array or a file). Never raises for a bad photo: returns a ``no_fix``."""

    def localize_file(
        self,
        path: str | Path,
        *,
        heading_offset_deg: float = 0.0,
        prior: Prior | None = None,
        fill_metadata: Callable[[PhotoMetadata], PhotoMetadata] | None = None,
    ) -> LocalizationResult:
        """One photo file (:func:`localize_file`)."""
        return localize_file(self, path, heading_offset_deg=heading_offset_deg, prior=prior,
                             fill_metadata=fill_metadata)  # fmt: skip


def localize_file(
    localizer: PhotoLocalizer,
    path: str | Path,
    *,
    heading_offset_deg: float = 0.0,
    prior: Prior | None = None,
    fill_metadata: Callable[[PhotoMetadata], PhotoMetadata] | None = None,
) -> LocalizationResult:
    """One photo file: read it and its metadata, apply the heading offset, localize. Never raises for the photo.

    ``fill_metadata`` may complete the photo's metadata before localization (e.g. from autopilot telemetry)."""
    t0 = time.perf_counter()
    try:
        image, meta = load_photo(path, min_long_side=localizer.decode_long_side)
    except ImageReadError as exc:
        return unreadable_result(Path(path).name, exc, time.perf_counter() - t0)
    if fill_metadata is not None:
        meta = fill_metadata(meta)
    if heading_offset_deg:
        meta = meta.with_heading_offset(heading_offset_deg)
    result = localizer.localize(image, meta, prior, filename=Path(path).name)
    result.time_s = time.perf_counter() - t0
    # recorded for scoring only (the estimate never reads the photo's GPS)
    result.extra["exif_latitude"], result.extra["exif_longitude"] = meta.latitude, meta.longitude
    return result
