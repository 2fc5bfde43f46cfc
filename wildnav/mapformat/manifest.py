"""The manifest (``map.json``) and its tile records: what a map holds and where each tile lies on Earth.

Tile ids are ``r{row:04d}_c{col:04d}`` in the output grid (row 0 at the north edge).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from affine import Affine
from pyproj import CRS

from wildnav.errors import MapFormatError
from wildnav.geo import LngLatBbox, local_transformer, lonlat_to_pixel, pixel_to_lonlat, quads_meet_disc
from wildnav.mapformat.names import (
    CORNER_NAMES,
    CSV_COLUMNS,
    LAYERED_FORMAT_VERSION,
    MANIFEST_NAME,
    MAP_FORMAT,
    MAP_FORMAT_VERSION,
    READABLE_FORMAT_VERSIONS,
)


def tile_id(row: int, col: int) -> str:
    """The id of the output tile at grid ``row``, ``col``."""
    return f"r{row:04d}_c{col:04d}"


def settings_hash(settings: dict[str, Any]) -> str:
    """A stable short hash of a JSON-serialisable settings dict."""
    blob = json.dumps(settings, sort_keys=True, separators=(",", ":"), default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


@dataclass
class TileRecord:
    """One output tile: where its pixels lie on Earth and how to check its file.

    A tile answers its own geography (:meth:`pixel_to_lonlat`, :meth:`lonlat_to_pixel`, :meth:`contains`,
    :meth:`meets_disc`) in its map's CRS, which the manifest gives it (``crs``; not stored per tile)."""

    id: str
    file: str  # relative to the map folder
    row: int
    col: int
    width: int
    height: int
    transform: tuple[float, float, float, float, float, float]  # affine a, b, c, d, e, f (map units)
    corners: dict[str, tuple[float, float]]  # corner name -> (lat, lon), pixel-extent corners
    valid_fraction: float
    sha256: str
    keypoints: dict[str, int] = field(default_factory=dict)  # extractor conf -> keypoint count
    crs: str = field(default="", repr=False, compare=False)  # the map's CRS (set by MapManifest)

    @property
    def affine(self) -> Affine:
        """The tile's pixel -> map affine transform."""
        return Affine(*self.transform)

    def bounds(self) -> tuple[float, float, float, float]:
        """(left, bottom, right, top) in the map CRS (axis-aligned tiles)."""
        t = self.affine
        xs = [t.c, t.c + t.a * self.width]
        ys = [t.f, t.f + t.e * self.height]
        return min(xs), min(ys), max(xs), max(ys)

    def _crs(self) -> str:
        if not self.crs:
            raise MapFormatError(f"tile {self.id} has no CRS (a TileRecord outside a MapManifest)")
        return self.crs

    def pixel_to_lonlat(self, px: np.ndarray | float, py: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Tile pixel ``(x, y)`` (corner-origin, full tile pixels) to WGS84 ``(lon, lat)``."""
        return pixel_to_lonlat(self.affine, self._crs(), px, py)

    def lonlat_to_pixel(self, lon: np.ndarray | float, lat: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 ``(lon, lat)`` to tile pixel ``(x, y)``."""
        return lonlat_to_pixel(self.affine, self._crs(), lon, lat)

    def contains(self, lon: float, lat: float) -> bool:
        """Whether the ground point ``(lon, lat)`` lies on this tile's footprint."""
        px, py = self.lonlat_to_pixel(lon, lat)
        return bool(0.0 <= float(px) <= self.width and 0.0 <= float(py) <= self.height)

    def corner_lonlats(self) -> np.ndarray:
        """(4, 2) the footprint's corners as (lon, lat), TL, TR, BR, BL (from ``corners``)."""
        return np.array([self.corners[n][::-1] for n in CORNER_NAMES], float)

    def meets_disc(self, lat: float, lon: float, radius_m: float) -> bool:
        """Whether the footprint meets the ground disc of ``radius_m`` around ``(lat, lon)``."""
        proj = local_transformer(lat, lon)
        x, y = proj.transform(*self.corner_lonlats().T)
        return bool(quads_meet_disc(np.stack([x, y], axis=-1)[None], radius_m)[0])

    @staticmethod
    def corners_for(transform: Affine, crs: CRS | str, width: int, height: int) -> dict[str, tuple[float, float]]:
        """The four pixel-extent corners of a ``width`` x ``height`` image as (lat, lon), via pyproj."""
        px = np.array([0, width, width, 0], float)
        py = np.array([0, 0, height, height], float)
        lon, lat = pixel_to_lonlat(transform, crs, px, py)
        return {n: (float(lat[i]), float(lon[i])) for i, n in enumerate(CORNER_NAMES)}

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        del d["crs"]
        d["transform"] = list(self.transform)
        d["corners"] = {k: list(v) for k, v in self.corners.items()}
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TileRecord:
        try:
            return cls(
                id=str(d["id"]),
                file=str(d["file"]),
                row=int(d["row"]),
                col=int(d["col"]),
                width=int(d["width"]),
                height=int(d["height"]),
                transform=tuple(float(v) for v in d["transform"])[:6],  # type: ignore[arg-type]
                corners={k: (float(v[0]), float(v[1])) for k, v in d["corners"].items()},
                valid_fraction=float(d["valid_fraction"]),
                sha256=str(d["sha256"]),
                keypoints={k: int(v) for k, v in d.get("keypoints", {}).items()},
            )
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise MapFormatError(f"malformed tile entry in {MANIFEST_NAME}: {exc!r}") from exc


@dataclass
class MapManifest:
    """``map.json``: everything ``wildnav`` needs to know about a map, and how it was built."""

    name: str
    crs: str  # "EPSG:32635" when it has an EPSG code, else WKT
    gsd_m: float
    tile_width: int
    tile_height: int
    overlap: float
    bbox: LngLatBbox
    sources: list[dict[str, Any]] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)  # build settings that define the map
    settings_hash: str = ""
    tool_version: str = ""
    created: str = ""
    updated: str = ""
    complete: bool = False
    missing: list[str] = field(default_factory=list)  # planned tile ids not (yet) written
    grid: dict[str, Any] = field(default_factory=dict)  # rows, cols, origin, step in pixels
    features: dict[str, Any] = field(default_factory=dict)  # conf name -> summary (hash, tiles, keypoints)
    tiles: list[TileRecord] = field(default_factory=list)
    format: str = MAP_FORMAT
    format_version: int = MAP_FORMAT_VERSION
    # refreshed imagery layers, oldest first (format version 2; wildnav.mapformat.layers.LayerRecord.to_json)
    layers: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        for t in self.tiles:  # every tile of a map answers in the map's CRS
            t.crs = self.crs

    @property
    def pyproj_crs(self) -> CRS:
        return CRS.from_user_input(self.crs)

    def corner_array(self) -> np.ndarray:
        """(T, 4, 2) every tile's footprint corners as (lon, lat), TL, TR, BR, BL, in manifest order."""
        return np.array([t.corner_lonlats() for t in self.tiles], float).reshape(-1, 4, 2)

    def centre(self) -> tuple[float, float]:
        """(lat, lon) of the mean of the tile corners: the origin of the map's local frame."""
        c = self.corner_array()
        return float(c[..., 1].mean()), float(c[..., 0].mean())

    def tiles_meeting_disc(self, lat: float, lon: float, radius_m: float) -> list[str]:
        """Ids of the tiles whose footprint meets the ground disc of ``radius_m`` around ``(lat, lon)``.

        Computed in the azimuthal-equidistant frame of the map's centre (one cached transformer per map): over a
        map of 50 km, distances there are true to ~1e-5 of their length."""
        if not self.tiles:
            return []
        corners = self.corner_array()
        proj = local_transformer(float(corners[..., 1].mean()), float(corners[..., 0].mean()))
        x, y = proj.transform(corners[..., 0], corners[..., 1])
        cx, cy = proj.transform(lon, lat)
        hit = quads_meet_disc(np.stack([np.asarray(x) - cx, np.asarray(y) - cy], axis=-1), radius_m)
        return [t.id for t, h in zip(self.tiles, hit, strict=True) if h]

    def tile(self, tid: str) -> TileRecord:
        for t in self.tiles:
            if t.id == tid:
                return t
        raise KeyError(tid)

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "format": self.format,
            # a map with layers is version 2 (an older wildnav refuses it); one without stays readable by version 1
            "format_version": LAYERED_FORMAT_VERSION if self.layers else self.format_version,
            "name": self.name,
            "crs": self.crs,
            "gsd_m": self.gsd_m,
            "tile_size_px": [self.tile_width, self.tile_height],
            "overlap": self.overlap,
            "bbox": list(self.bbox),
            "sources": self.sources,
            "settings": self.settings,
            "settings_hash": self.settings_hash,
            "tool_version": self.tool_version,
            "created": self.created,
            "updated": self.updated,
            "complete": self.complete,
            "missing": self.missing,
            "grid": self.grid,
            "features": self.features,
            "tiles": [t.to_json() for t in self.tiles],
        }
        if self.layers:
            d["layers"] = self.layers
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> MapManifest:
        if d.get("format") != MAP_FORMAT:
            raise MapFormatError(f"not a wildnav map manifest (format={d.get('format')!r})")
        version = d.get("format_version")
        if version not in READABLE_FORMAT_VERSIONS:
            readable = ", ".join(str(v) for v in READABLE_FORMAT_VERSIONS)
            raise MapFormatError(f"map format version {version} is not supported (this wildnav reads versions "
                                 f"{readable}); update wildnav to read this map")
        try:
            width, height = (int(v) for v in d["tile_size_px"])
            return cls(
                name=str(d["name"]),
                crs=str(d["crs"]),
                gsd_m=float(d["gsd_m"]),
                tile_width=width,
                tile_height=height,
                overlap=float(d["overlap"]),
                bbox=LngLatBbox(*(float(v) for v in d["bbox"])),
                sources=list(d.get("sources", [])),
                settings=dict(d.get("settings", {})),
                settings_hash=str(d.get("settings_hash", "")),
                tool_version=str(d.get("tool_version", "")),
                created=str(d.get("created", "")),
                updated=str(d.get("updated", "")),
                complete=bool(d.get("complete", False)),
                missing=[str(m) for m in d.get("missing", [])],
                grid=dict(d.get("grid", {})),
                features=dict(d.get("features", {})),
                tiles=[TileRecord.from_json(t) for t in d.get("tiles", [])],
                format_version=int(version),
                layers=[dict(x) for x in d.get("layers", [])] if version == LAYERED_FORMAT_VERSION else [],
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise MapFormatError(f"malformed {MANIFEST_NAME}: {exc!r}") from exc


def map_csv_text(manifest: MapManifest) -> str:
    """``map.csv`` in the original wildnav layout (one row per tile, corners as lat/lon)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for t in manifest.tiles:
        tl, br = t.corners["top_left"], t.corners["bottom_right"]
        writer.writerow([Path(t.file).name, f"{tl[0]:.8f}", f"{tl[1]:.8f}", f"{br[0]:.8f}", f"{br[1]:.8f}"])
    return buf.getvalue()
