"""One output tile of a build: the task (a small picklable value), its result, and the pure function that renders
and writes it (:func:`run_tile_task`), which runs in any process: in-process, a process pool, or a dask worker
(:mod:`tilegen.cluster`). :mod:`tilegen.build` plans the tasks and orchestrates them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from affine import Affine

from tilegen.http import FetchConfig
from tilegen.render import render_raster
from tilegen.sources import SourceSpec
from tilegen.tiffio import write_tile_tiff
from tilegen.xyz import render_remote
from wildnav.errors import SourceError
from wildnav.features import get_extractor
from wildnav.features.cache import cache_status, convert_tile_cache, write_tile_features
from wildnav.mapformat import MapFolder, TileRecord, sha256_file


@dataclass(frozen=True)
class TileTask:
    """Everything a worker in any process needs to render and write one output tile (no live objects)."""

    map_dir: str
    tile_id: str
    row: int
    col: int
    width: int
    height: int
    transform: tuple[float, float, float, float, float, float]
    crs: str
    sources: tuple[SourceSpec, ...]
    raster_files: tuple[tuple[int, ...], ...]  # per source: indexes of its files touching this tile
    zoom: int | None
    resampling: str
    fetch: FetchConfig
    features: str = "none"
    copyright: str = ""
    source_tiles: int = 0
    src_nodata: float | None = None  # remote source tiles this tile needs (planning estimate)
    levels: tuple[str, ...] = ()  # the cache levels of ``features`` to write (wildnav.features.pyramid.map_levels)


@dataclass
class TileResult:
    """What ``run_tile_task`` did with one tile."""

    tile_id: str
    status: str  # "written", "empty" (no valid pixel, nothing written) or "missing" (a source failed)
    record: TileRecord | None = None
    message: str = ""
    fetched: int = 0
    from_cache: int = 0
    holes: int = 0
    seconds: float = 0.0



def run_tile_task(task: TileTask) -> TileResult:
    """Render, write and describe one output tile. Pure and picklable: safe in any worker process.

    Raises only for fatal source errors (e.g. a server that forbids access); a tile that cannot be
    completed because some source tiles failed comes back with status ``"missing"``.
    """
    t0 = time.perf_counter()
    transform = Affine(*task.transform)
    folder = MapFolder(task.map_dir)
    rgb = np.zeros((3, task.height, task.width), np.uint8)
    valid = np.zeros((task.height, task.width), bool)
    stats = {"fetched": 0, "from_cache": 0, "holes": 0}
    for spec, file_idx in zip(task.sources, task.raster_files, strict=True):
        if spec.kind == "raster":
            if not file_idx:
                continue
            files = [spec.files[i] for i in file_idx]
            s_rgb, s_valid = render_raster(
                files, task.crs, transform, task.width, task.height, task.resampling, task.src_nodata
            )
        else:
            try:
                s_rgb, s_valid, st = render_remote(
                    spec, task.zoom, task.crs, transform, task.width, task.height, task.resampling, task.fetch
                )
            except SourceError as exc:
                if getattr(exc, "fatal", False):
                    raise
                return TileResult(task.tile_id, "missing", message=str(exc), seconds=time.perf_counter() - t0)
            for k in stats:
                stats[k] += st.get(k, 0)
        if not valid.any():
            rgb, valid = s_rgb, s_valid
        else:
            fill = s_valid & ~valid
            np.copyto(rgb, s_rgb, where=fill[None])
            valid |= fill
        if valid.all():
            break
    path = folder.tile_path(task.tile_id)
    frac = float(valid.mean())
    if frac == 0.0:
        path.unlink(missing_ok=True)
        return TileResult(task.tile_id, "empty", seconds=time.perf_counter() - t0, **stats)
    write_tile_tiff(
        path, rgb, valid, transform, task.crs, description=f"wildnav map tile {task.tile_id}", copyright=task.copyright
    )
    record = TileRecord(
        id=task.tile_id,
        file=str(path.relative_to(folder.root)),
        row=task.row,
        col=task.col,
        width=task.width,
        height=task.height,
        transform=task.transform,
        corners=TileRecord.corners_for(transform, task.crs, task.width, task.height),
        valid_fraction=round(frac, 6),
        sha256=sha256_file(path),
    )
    if task.features != "none":
        _write_features(folder, record, task.features, rgb, valid, task.levels)
    return TileResult(task.tile_id, "written", record=record, seconds=time.perf_counter() - t0, **stats)


def feature_levels_of(name: str, levels: Sequence[str]) -> list[str]:
    """The configurations ``--features name`` writes: the planned ``levels`` (a task of an older plan: ``name``)."""
    return list(levels) or [name]


def _write_features(
    folder: MapFolder, record: TileRecord, name: str, rgb: np.ndarray, valid: np.ndarray, levels: Sequence[str] = ()
) -> None:
    """Compute and cache the tile's features at every planned level of ``name`` (sets ``record.keypoints``)."""
    image = np.ascontiguousarray(rgb.transpose(1, 2, 0))
    for level in feature_levels_of(name, levels):
        write_tile_features(folder, record, get_extractor(level), image, mask=valid)


def features_complete(folder: MapFolder, record: TileRecord, features: str, levels: Sequence[str] = ()) -> bool:
    """Whether a tile's feature caches for ``features`` (every planned level) are present and valid for this tile (a
    cache stored at a higher descriptor precision than the configuration's is converted first, without
    re-extraction)."""
    if features == "none":
        return True
    for level in feature_levels_of(features, levels):
        extractor = get_extractor(level)
        status = cache_status(folder, record, extractor)
        if status == "convertible":
            convert_tile_cache(folder, record, extractor)
        elif status != "ok":
            return False
    return True
