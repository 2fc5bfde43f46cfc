"""Flight paths over a source: lawn-mower, random, or a GeoJSON line, at a height and speed."""

from __future__ import annotations

import itertools
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pyproj import CRS

from wildnav.camera import CameraModel, CameraPose, footprint
from wildnav.errors import InvalidInputError
from wildnav.geo import GEOD, WGS84, transformer
from wildnav.simulate.render import local_crs
from wildnav.simulate.source import GeoSource

log = logging.getLogger(__name__)

PATH_KINDS = ("lawnmower", "random")


@dataclass(frozen=True)
class Waypoint:
    lon: float
    lat: float
    heading_deg: float
    altitude_m: float | None = None  # this photo's height above ground (None: the flight's ``altitude_m``)


def footprint_radius_m(camera: CameraModel, altitude_m: float, tilt_deg: float = 0.0) -> float:
    """Largest ground distance from the nadir to a photo corner (any heading, tilt up to ``tilt_deg``)."""
    worst = 0.0
    for p, r in ((-90 + tilt_deg, 0.0), (-90 - tilt_deg, 0.0), (-90.0, tilt_deg), (-90.0, -tilt_deg)):
        fp = footprint(camera, CameraPose(0, 0, altitude_m, 0.0, p, r))
        if not np.all(np.isfinite(fp)):
            raise InvalidInputError(f"a tilt of {tilt_deg} degrees shows the horizon")
        worst = max(worst, float(np.hypot(fp[:, 0], fp[:, 1]).max()))
    return worst


def flyable_rect(source: GeoSource, margin_m: float) -> tuple[CRS, tuple[float, float, float, float]]:
    """The source's local frame (centred on it) and the axis-aligned rectangle inside it, ``margin_m`` in."""
    frame = local_crs(*source.center_lonlat)
    left, bottom, right, top = source.bounds
    n = 11
    xs = np.concatenate([np.full(n, left), np.full(n, right), np.linspace(left, right, n), np.linspace(left, right, n)])
    ys = np.concatenate([np.linspace(bottom, top, n), np.linspace(bottom, top, n), np.full(n, bottom), np.full(n, top)])
    ex, ey = transformer(source.crs, frame).transform(xs, ys)
    ex, ey = np.asarray(ex), np.asarray(ey)
    rect = (ex[:n].max() + margin_m, ey[2 * n:3 * n].max() + margin_m,
            ex[n:2 * n].min() - margin_m, ey[3 * n:].min() - margin_m)
    return frame, rect


def plan_path(source: GeoSource, kind: str, count: int, camera: CameraModel, altitude_m: float,
              tilt_deg: float = 0.0, seed: int = 0) -> list[Waypoint]:
    """Photo positions and headings: ``lawnmower``, ``random``, or a GeoJSON file (LineString / Points)."""
    if count < 1:
        raise InvalidInputError(f"--count must be at least 1, got {count}")
    radius = footprint_radius_m(camera, altitude_m, 3 * tilt_deg)
    if kind not in PATH_KINDS:
        return _geojson_path(source, Path(kind), count)
    frame, (x0, y0, x1, y1) = flyable_rect(source, radius)
    if x1 <= x0 or y1 <= y0:
        w = (x1 - x0) + 2 * radius
        hgt = (y1 - y0) + 2 * radius
        raise InvalidInputError(
            f"the source is {w:.0f} x {hgt:.0f} m but a photo from {altitude_m:g} m covers a {2 * radius:.0f} m circle;"
            " lower --altitude or use a larger raster"
        )
    rng = np.random.default_rng(seed)
    pts: list[tuple[float, float, float]] = []
    if kind == "random":
        for _ in range(count):
            pts.append((rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(0, 360)))
    else:
        along_x = (x1 - x0) >= (y1 - y0)
        length, across = ((x1 - x0), (y1 - y0)) if along_x else ((y1 - y0), (x1 - x0))
        n_lines = max(1, min(count, round(math.sqrt(count * across / max(length, 1e-9)))))
        per_line = math.ceil(count / n_lines)
        for li in range(n_lines):
            c = 0.5 if n_lines == 1 else li / (n_lines - 1)
            for k in range(per_line):
                a = 0.5 if per_line == 1 else k / (per_line - 1)
                if li % 2:
                    a = 1 - a
                if along_x:
                    pts.append((x0 + a * (x1 - x0), y1 - c * (y1 - y0), 270.0 if li % 2 else 90.0))
                else:
                    pts.append((x0 + c * (x1 - x0), y0 + a * (y1 - y0), 180.0 if li % 2 else 0.0))
        pts = pts[:count]
    arr = np.array(pts, float)
    lon, lat = transformer(frame, WGS84).transform(arr[:, 0], arr[:, 1])
    return [Waypoint(float(a), float(b), float(h) % 360) for a, b, h in zip(lon, lat, arr[:, 2], strict=True)]


def route_waypoints(source: GeoSource, path: str | Path, name: str, step_m: float) -> list[Waypoint]:
    """Photos every ``step_m`` metres along the LineString named ``name`` in a ``wildnav plan`` GeoJSON (its
    ``route`` property: ``planned`` or ``straight``; a file with one LineString: that one)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise InvalidInputError(f"--route {path}: not a readable GeoJSON file: {exc}") from exc
    feats = data.get("features", [data]) if data.get("type") == "FeatureCollection" else [data]
    lines = [f for f in feats if isinstance(f, dict) and (f.get("geometry") or {}).get("type") == "LineString"]
    named = [f for f in lines if (f.get("properties") or {}).get("route") == name]
    if named:
        lines = named[:1]
    if len(lines) != 1:
        raise InvalidInputError(f"--route {path}: no LineString with route={name!r} (and not exactly one LineString)")
    coords = lines[0]["geometry"]["coordinates"]
    length = sum(GEOD.inv(a[0], a[1], b[0], b[1])[2] for a, b in itertools.pairwise(coords))
    if not step_m > 0:
        raise InvalidInputError("--speed and --interval must be positive")
    count = max(math.floor(length / step_m + 1e-3) + 1, 2)  # a photo at each end and every step_m between
    return _geojson_path(source, path, count, data={"type": "FeatureCollection", "features": lines})


def _geojson_path(source: GeoSource, path: Path, count: int, data: dict[str, Any] | None = None) -> list[Waypoint]:
    if data is not None:
        return _geojson_waypoints(source, path, count, data)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise InvalidInputError(
            f"--path must be lawnmower, random or a GeoJSON file; cannot read {path}: {exc}"
        ) from exc
    return _geojson_waypoints(source, path, count, data)


def _geojson_waypoints(source: GeoSource, path: Path, count: int, data: dict[str, Any]) -> list[Waypoint]:
    feats = data.get("features", [data]) if data.get("type") == "FeatureCollection" else [data]
    lines: list[list[tuple[float, float]]] = []
    points: list[tuple[float, float, float | None]] = []
    for f in feats:
        geom = f.get("geometry", f) if isinstance(f, dict) else None
        props = f.get("properties") or {} if isinstance(f, dict) else {}
        gtype = (geom or {}).get("type")
        coords = (geom or {}).get("coordinates")
        if gtype == "LineString":
            lines.append([(c[0], c[1]) for c in coords])
        elif gtype == "MultiLineString":
            lines.extend([[(c[0], c[1]) for c in line] for line in coords])
        elif gtype == "Point":
            hd = props.get("heading")
            points.append((coords[0], coords[1], float(hd) if hd is not None else None))
        elif gtype == "MultiPoint":
            points.extend((c[0], c[1], None) for c in coords)
    frame = local_crs(*source.center_lonlat)
    fwd = transformer(WGS84, frame)
    out: list[Waypoint] = []
    if lines:
        xy = [np.column_stack(fwd.transform(*np.array(line, float).T)) for line in lines if len(line) >= 2]
        segs = [(a, b) for line in xy for a, b in itertools.pairwise(line)]
        lens = np.array([np.hypot(*(b - a)) for a, b in segs])
        if not len(segs) or lens.sum() <= 0:
            raise InvalidInputError(f"{path}: the LineString has no length")
        cum = np.concatenate([[0], np.cumsum(lens)])
        for s in np.linspace(0, cum[-1], count) if count > 1 else [cum[-1] / 2]:
            i = int(min(np.searchsorted(cum, s, side="right") - 1, len(segs) - 1))
            a, b = segs[i]
            p = a + (b - a) * ((s - cum[i]) / max(lens[i], 1e-9))
            d = b - a
            out.append(Waypoint(*(float(v) for v in transformer(frame, WGS84).transform(p[0], p[1])),
                                math.degrees(math.atan2(d[0], d[1])) % 360))
    elif points:
        pts = points[:count]
        for i, (lon, lat, hd) in enumerate(pts):
            if hd is None:
                j = i + 1 if i + 1 < len(pts) else i - 1
                hd = GEOD.inv(lon, lat, pts[j][0], pts[j][1])[0] if j >= 0 and len(pts) > 1 else 0.0
                if j < i:
                    hd += 180.0
            out.append(Waypoint(float(lon), float(lat), float(hd) % 360))
    else:
        raise InvalidInputError(f"{path}: no LineString or Point geometry found")
    return out


# ---------------------------------------------------------------------------------------------------------
# Flights
# ---------------------------------------------------------------------------------------------------------


