"""Look at a built map: a summary (``tilegen info``) and a full integrity check (``tilegen verify``)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rasterio
from pyproj import CRS
from rasterio.errors import RasterioError

from wildnav.atomic import is_partial
from wildnav.errors import WildnavError
from wildnav.features.cache import verify_caches
from wildnav.geo import GEOD
from wildnav.mapformat import LayerFolder, MapFolder, MapManifest, layer_records, sha256_file

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a map folder."""

    kind: str  # "missing-file", "checksum", "unreadable", "georef", "orphan", "partial", "incomplete", "cache-*"
    tile: str
    message: str


def _area_km2(manifest: MapManifest) -> float:
    w, s, e, n = manifest.bbox
    lons, lats = [w, e, e, w], [n, n, s, s]
    area, _ = GEOD.polygon_area_perimeter(lons, lats)
    return abs(area) / 1e6


def _disk_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def map_summary(root: str | Path) -> dict[str, Any]:
    """What ``tilegen info`` prints, as a dict."""
    folder = MapFolder(root)
    m = folder.load()
    feats: dict[str, Any] = {}
    for conf, info in m.features.items():
        cached = sum(1 for t in m.tiles if folder.cache_path(conf, t.id).is_file())
        feats[conf] = {
            "tiles_cached": cached,
            "tiles_total": len(m.tiles),
            "keypoints_mean": info.get("keypoints_mean"),
            "model": info.get("model"),
        }
    fdir = folder.root / "features"
    if fdir.is_dir():
        for p in sorted(d for d in fdir.iterdir() if d.is_dir() and d.name not in feats):
            feats[p.name] = {"tiles_cached": len(list(p.glob("*.npz"))), "tiles_total": len(m.tiles), "unlisted": True}
    valid = [t.valid_fraction for t in m.tiles]
    return {
        "map": str(folder.root),
        "name": m.name,
        "format": f"{m.format} v{m.format_version}",
        "tool_version": m.tool_version,
        "created": m.created,
        "updated": m.updated,
        "bbox": list(m.bbox),
        "area_km2": round(_area_km2(m), 4),
        "crs": m.crs,
        "crs_name": CRS.from_user_input(m.crs).name,
        "gsd_m": m.gsd_m,
        "zoom": m.settings.get("zoom"),
        "tile_size_px": [m.tile_width, m.tile_height],
        "overlap": m.overlap,
        "grid": [m.grid.get("rows"), m.grid.get("cols")],
        "tiles": len(m.tiles),
        "empty_cells": len(m.grid.get("empty", [])),
        "missing": len(m.missing),
        "complete": m.complete and not m.missing,
        "valid_fraction_mean": round(sum(valid) / len(valid), 4) if valid else 0.0,
        "sources": m.sources,
        "features": feats,
        "disk_bytes": _disk_bytes(folder.root),
        "layers": [{"name": r.name, "captured": r.captured, "created": r.created, "tiles": len(r.tiles),
                    "photos_used": len(r.flight.get("photos_used", [])),
                    "photos_refused": r.flight.get("photos_refused", len(r.refused)),
                    "results": r.flight.get("results")} for r in layer_records(m)],
        "stale": stale_scores(m),
    }


def stale_scores(m: MapManifest) -> dict[str, dict[str, Any]]:
    """Per tile the newest refresh's verdict: ``stale`` (share of the tile's area where its fixed photos disagree
    with the original imagery), ``coverage`` (share the photos covered), the layer and its capture time. Tiles no
    refresh saw are left out (unknown)."""
    out: dict[str, dict[str, Any]] = {}
    for rec in layer_records(m):  # oldest first: the newest verdict wins
        for tid, q in rec.quality.items():
            out[tid] = {"stale": q.get("stale"), "coverage": q.get("coverage"), "photos": q.get("photos"),
                        "layer": rec.name, "captured": rec.captured}
    return dict(sorted(out.items()))


def _cache_problems(folder: MapFolder, manifest: MapManifest) -> list[Problem]:
    """Feature-cache problems from the features package's verifier."""
    return [
        Problem(f"cache-{p.kind}", p.tile, p.message)  # type: ignore[attr-defined]
        for p in verify_caches(folder, manifest)
    ]


def verify_map(root: str | Path, *, check_caches: bool = True) -> tuple[MapManifest, list[Problem]]:
    """Re-check every tile (file present, sha256, georeferencing matches map.json) and the feature caches."""
    folder = MapFolder(root)
    m = folder.load()
    problems: list[Problem] = []
    crs = CRS.from_user_input(m.crs)
    for t in m.tiles:
        path = folder.tile_path(t)
        if not path.is_file():
            problems.append(Problem("missing-file", t.id, f"{path} is missing"))
            continue
        if sha256_file(path) != t.sha256:
            problems.append(Problem("checksum", t.id, f"{path} does not match its sha256 in map.json"))
            continue
        try:
            with rasterio.open(path) as ds:
                ok = (
                    ds.width == t.width
                    and ds.height == t.height
                    and ds.crs is not None
                    and CRS.from_user_input(ds.crs.to_wkt()) == crs
                    and all(abs(a - b) < 1e-6 for a, b in zip(tuple(ds.transform)[:6], t.transform, strict=True))
                )
        except RasterioError as exc:
            problems.append(Problem("unreadable", t.id, f"{path}: {exc}"))
            continue
        if not ok:
            problems.append(Problem("georef", t.id, f"{path}: size, CRS or transform differ from map.json"))
    known = {Path(t.file).name for t in m.tiles}
    if folder.tiles_dir.is_dir():
        for p in sorted(folder.tiles_dir.iterdir()):
            if is_partial(p):
                problems.append(Problem("partial", p.name, f"{p} is a leftover of an interrupted write"))
            elif p.suffix == ".tif" and p.name not in known:
                problems.append(Problem("orphan", p.stem, f"{p} is not listed in map.json"))
    for tid in m.missing:
        problems.append(Problem("incomplete", tid, f"tile {tid} was planned but never written (re-run the build)"))
    for rec in layer_records(m):  # a refreshed map's layers: their tiles against their own map.json
        try:
            lm = LayerFolder(folder, rec.name).load()
        except WildnavError as exc:
            problems.append(Problem("layer", rec.name, str(exc)))
            continue
        listed = {t.id: t for t in lm.tiles}
        for tid in rec.tiles:
            t = listed.get(tid)
            path = folder.root / rec.path / (t.file if t else f"tiles/{tid}.tif")
            if t is None or not path.is_file():
                problems.append(Problem("missing-file", f"{tid}@{rec.name}", f"{path} is missing"))
            elif sha256_file(path) != t.sha256:
                problems.append(Problem("checksum", f"{tid}@{rec.name}", f"{path} does not match its layer's sha256"))
    if check_caches:
        cache = _cache_problems(folder, m)
        if cache:
            problems.extend(cache)
    return m, problems
