"""A named combination of extractors: localize with the first; a photo it cannot fix goes to the next.

``wildnav run --extractor aliked+disk`` (:func:`wildnav.localize.factory.build_localizer`) needs the map's caches of
every extractor named (``tilegen features --map M --extractor disk`` adds them). A photo that the first extractor fixes
costs what it costs alone; only its ``no_fix`` photos pay for the next one. Measured in bench/RESULTS.md
("real"): on colorado-forest's degraded map ALIKED misses one view of 10, which DISK fixes.

A later extractor's fix is reported only when it also passes the first one's trust bar (:func:`trust_failure`:
the first localizer's ``min_confidence`` and the acceptance thresholds a result carries): each localizer decides
with its own options, and a chain put together from localizers of different options must not report, as its
own, a fix its first localizer would have refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from wildnav.errors import ImageReadError
from wildnav.localize.base import PhotoLocalizer
from wildnav.localize.config import LocalizerConfig
from wildnav.localize.result import LocalizationResult, Prior, unreadable_result
from wildnav.metadata import PhotoMetadata
from wildnav.photos import photo_input

#: What separates the extractors of a combination in an ``--extractor`` value.
SEPARATOR = "+"


def trust_failure(result: LocalizationResult, config: LocalizerConfig) -> str | None:
    """The ``no_fix`` reason of the first test of ``config``'s trust bar that the fix ``result`` fails, or None:
    at least ``min_inliers`` inliers, an inlier ratio of ``min_inlier_ratio``, a second ratio of at most
    ``max_second_ratio`` and a confidence of ``min_confidence`` (the acceptance checks that need the homography
    itself, anisotropy, scale and tile margin, ran in the localizer that made the fix)."""
    acc, dec = config.acceptance, config.decision
    if result.inliers < acc.min_inliers:
        return "few_matches"
    if result.inlier_ratio < acc.min_inlier_ratio:
        return "low_inlier_ratio"
    if result.second_ratio > acc.max_second_ratio:
        return "ambiguous"
    if result.confidence < dec.min_confidence:
        return "low_confidence"
    return None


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
        """The first fix of the chain (``extra["extractor"]`` names whose) that passes the first localizer's trust
        bar (:func:`trust_failure`), else the first extractor's no_fix. A later fix that fails it is not reported:
        the chain goes on, and the no_fix's ``extra["untrusted"]`` names each such extractor with the test its fix
        failed."""
        try:
            image, metadata, filename = photo_input(image_or_path, metadata, filename, self.decode_long_side)
        except ImageReadError as exc:  # a file that does not decode: no_fix:unreadable_image or corrupt_image
            return unreadable_result(filename or Path(str(image_or_path)).name, exc)
        first: LocalizationResult | None = None
        untrusted: dict[str, str] = {}
        spent = 0.0
        for name, loc in self.chain:
            result = loc.localize(image, metadata, prior, filename=filename)
            spent += result.time_s or 0.0
            result.extra["extractor"] = name
            if first is None:
                first = result
            elif result.is_fix and (reason := trust_failure(result, self.first.config)) is not None:
                untrusted[name] = reason
                continue
            if result.is_fix:
                result.time_s = spent
                return result
        assert first is not None
        first.time_s = spent
        first.extra["tried"] = [name for name, _ in self.chain]
        if untrusted:
            first.extra["untrusted"] = untrusted
        return first
