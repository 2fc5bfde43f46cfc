"""A named combination of extractors: localize with the first; a photo it cannot fix goes to the next.

``wildnav run --extractor aliked+disk`` (:func:`wildnav.localize.factory.build_localizer`) needs the map's caches of
every extractor named (``tilegen features --map M --extractor disk`` adds them). A photo that the first extractor fixes
costs what it costs alone; only its ``no_fix`` photos pay for the next one. Measured in bench/RESULTS.md
("real"): on colorado-forest's degraded map ALIKED misses one view of 10, which DISK fixes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from wildnav.errors import ImageReadError
from wildnav.localize.base import PhotoLocalizer
from wildnav.localize.result import LocalizationResult, Prior, unreadable_result
from wildnav.metadata import PhotoMetadata
from wildnav.photos import photo_input

#: What separates the extractors of a combination in an ``--extractor`` value.
SEPARATOR = "+"


class FallbackLocalizer(PhotoLocalizer):
    """Localizers of one map with different extractors, used as one: ``localize`` tries them in order until one
    gives a fix; the map, tiles, configuration and extractor are the first one's."""

    def __init__(self, localizers: list[PhotoLocalizer], names: list[str]) -> None:
        if len(localizers) < 2 or len(localizers) != len(names):
            raise ValueError("a FallbackLocalizer needs two localizers or more, one name each")
        self.first = localizers[0]
        self.chain = list(zip(names, localizers, strict=True))
        self.folder, self.manifest, self.tiles = self.first.folder, self.first.manifest, self.first.tiles
        self.config, self.extractor, self.load_time_s = self.first.config, self.first.extractor, self.first.load_time_s

    @property
    def decode_long_side(self) -> int:
        """The size a photo is decoded at: the largest that any of the extractors needs."""
        return max(int(loc.decode_long_side) for _, loc in self.chain)

    def localize(
        self,
        image_or_path: np.ndarray | str | Path,
        metadata: PhotoMetadata | None = None,
        prior: Prior | None = None,
        *,
        filename: str | None = None,
    ) -> LocalizationResult:
        """The first fix of the chain (``extra["extractor"]`` names whose), else the first extractor's no_fix."""
        try:
            image, metadata, filename = photo_input(image_or_path, metadata, filename, self.decode_long_side)
        except ImageReadError as exc:  # a file that does not decode: no_fix:unreadable_image or corrupt_image
            return unreadable_result(filename or Path(str(image_or_path)).name, exc)
        first: LocalizationResult | None = None
        spent = 0.0
        for name, loc in self.chain:
            result = loc.localize(image, metadata, prior, filename=filename)
            spent += result.time_s or 0.0
            result.extra["extractor"] = name
            if first is None:
                first = result
            if result.is_fix:
                result.time_s = spent
                return result
        assert first is not None
        first.time_s = spent
        first.extra["tried"] = [name for name, _ in self.chain]
        return first
