"""Compute one extractor's caches for every tile of an existing map (``tilegen features``): resumable."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

from wildnav.atomic import is_partial
from wildnav.errors import CacheMismatchError, ImageReadError, SourceError
from wildnav.features.cache import (
    cache_status,
    convert_tile_cache,
    load_cache_file,
    recompute_hint,
    update_features_summary,
    write_tile_features,
)
from wildnav.mapformat import MapFolder, MapManifest

log = logging.getLogger(__name__)


@dataclass
class FeaturesReport:
    """What :func:`compute_map_features` did."""

    extractor: str
    computed: list[str] = field(default_factory=list)
    kept: list[str] = field(default_factory=list)  # already valid, not recomputed
    corrupt_recomputed: list[str] = field(default_factory=list)
    converted: list[str] = field(default_factory=list)  # re-encoded at the configuration's precision, no model run
    failed: dict[str, str] = field(default_factory=dict)  # tile id -> reason
    seconds: float = 0.0

    @property
    def tiles_per_second(self) -> float:
        return len(self.computed) / self.seconds if self.seconds > 0 else 0.0


def compute_map_features(
    folder: MapFolder,
    manifest: MapManifest,
    extractor: Any,
    *,
    overwrite: bool = False,
    progress: bool = False,
) -> FeaturesReport:
    """Cache ``extractor``'s features for every tile; valid caches are kept unless ``overwrite``.

    Missing and corrupt caches are (re)computed. Caches that differ only by a higher descriptor precision (float16
    caches of an int8 configuration) are converted, without running the model. Caches of another configuration,
    weights or tile version are refused (:class:`CacheMismatchError`) unless ``overwrite``. A tile that cannot be
    read is reported in ``failed`` and skipped; the rest of the map is still cached. ``map.json`` gets the summary
    at the end (also when interrupted).
    """
    report = FeaturesReport(extractor.name)
    conf_dir = folder.features_dir(extractor.name)
    if conf_dir.is_dir():
        for p in conf_dir.iterdir():
            if is_partial(p):
                p.unlink(missing_ok=True)
    statuses = {t.id: ("overwrite" if overwrite else cache_status(folder, t, extractor)) for t in manifest.tiles}
    mismatched = [tid for tid, s in statuses.items() if s == "mismatch"]
    if mismatched:
        raise CacheMismatchError(
            f"{len(mismatched)} of {len(statuses)} caches in {conf_dir} were made with another configuration, other "
            f"weights or another version of their tile (e.g. {mismatched[0]}); recompute them with "
            f"{recompute_hint(folder, extractor.name)}"
        )
    to_convert: Any = [t for t in manifest.tiles if statuses[t.id] == "convertible"]
    if progress and to_convert:
        from tqdm import tqdm

        to_convert = tqdm(to_convert, desc=f"convert {extractor.name}", unit="tile", dynamic_ncols=True)
    for t in to_convert:
        convert_tile_cache(folder, t, extractor)
        report.converted.append(t.id)
        statuses[t.id] = "ok"
    if report.converted:
        log.info("%s: %d cache(s) converted to %s descriptors (no re-extraction)", extractor.name,
                 len(report.converted), extractor.conf["descriptor_dtype"])
    todo = [t for t in manifest.tiles if statuses[t.id] != "ok"]
    for t in manifest.tiles:
        if statuses[t.id] == "ok":
            if t.id not in report.converted:
                report.kept.append(t.id)
            if extractor.name not in t.keypoints:
                t.keypoints[extractor.name] = len(load_cache_file(folder.cache_path(extractor.name, t.id))[0])
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=f"features {extractor.name}", unit="tile", dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        for tile in todo:
            if statuses[tile.id] == "corrupt":
                log.warning("recomputing corrupt cache of tile %s", tile.id)
                report.corrupt_recomputed.append(tile.id)
            try:
                write_tile_features(folder, tile, extractor)
            except (ImageReadError, SourceError) as exc:
                log.error("tile %s skipped: %s", tile.id, exc)
                report.failed[tile.id] = str(exc)
                tile.keypoints.pop(extractor.name, None)
            else:
                report.computed.append(tile.id)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(kp=tile.keypoints.get(extractor.name, 0), refresh=False)
    finally:
        report.seconds = time.perf_counter() - t0
        if bar is not None:
            bar.close()
        update_features_summary(folder, manifest, extractor)
    return report
