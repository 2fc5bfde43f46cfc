"""Georeferencing helpers: CRS choice, pixel <-> map <-> WGS84 conversions (pyproj, affine).

Conventions: pixel coordinates are ``(x, y)`` = (column, row) with the origin at the top-left corner of
the top-left pixel (GDAL's convention, so pixel centres sit at ``+0.5``). Geographic coordinates are
passed as ``(lon, lat)`` in degrees unless a name says otherwise.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from affine import Affine
from pyproj import CRS, Geod, Transformer

from wildnav.errors import InvalidInputError

WGS84 = CRS.from_epsg(4326)
GEOD = Geod(ellps="WGS84")


class LngLatBbox(NamedTuple):
    """A WGS84 bounding box in degrees."""

    west: float
    south: float
    east: float
    north: float

    @property
    def center(self) -> tuple[float, float]:
        """(lon, lat) of the box centre."""
        return (self.west + self.east) / 2.0, (self.south + self.north) / 2.0


def parse_bbox(text: str) -> LngLatBbox:
    """Parse ``"W,S,E,N"`` (commas or spaces) into a validated :class:`LngLatBbox`."""
    parts = [p for p in text.replace(",", " ").split() if p]
    if len(parts) != 4:
        raise InvalidInputError(f"bbox must be W,S,E,N (4 numbers), got {text!r}")
    try:
        west, south, east, north = (float(p) for p in parts)
    except ValueError as exc:
        raise InvalidInputError(f"bbox must be 4 numbers W,S,E,N, got {text!r}") from exc
    return validate_bbox(LngLatBbox(west, south, east, north))


def validate_bbox(bbox: LngLatBbox) -> LngLatBbox:
    """Check ranges and order of a WGS84 bbox; raise :class:`InvalidInputError` when wrong."""
    west, south, east, north = bbox
    if not all(math.isfinite(v) for v in bbox):
        raise InvalidInputError(f"bbox has a non-finite value: {tuple(bbox)}")
    if not (-180 <= west <= 180 and -180 <= east <= 180):
        raise InvalidInputError(f"bbox longitudes must be in [-180, 180], got W={west} E={east}")
    if not (-85.06 <= south <= 85.06 and -85.06 <= north <= 85.06):
        raise InvalidInputError(f"bbox latitudes must be in [-85.06, 85.06], got S={south} N={north}")
    if west >= east:
        raise InvalidInputError(f"bbox is inverted or empty: west {west} >= east {east}")
    if south >= north:
        raise InvalidInputError(f"bbox is inverted or empty: south {south} >= north {north}")
    return LngLatBbox(west, south, east, north)


def utm_crs_for(lon: float, lat: float) -> CRS:
    """The WGS84 UTM zone CRS (EPSG:326xx north / 327xx south) containing ``(lon, lat)``."""
    zone = math.floor((lon + 180.0) / 6.0) % 60 + 1
    # Norway / Svalbard exceptions, as in the UTM standard
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    if 72.0 <= lat < 84.0:
        for lo, hi, z in ((0, 9, 31), (9, 21, 33), (21, 33, 35), (33, 42, 37)):
            if lo <= lon < hi:
                zone = z
    return CRS.from_epsg((32600 if lat >= 0 else 32700) + zone)


@lru_cache(maxsize=64)
def _transformer(src_wkt: str, dst_wkt: str) -> Transformer:
    return Transformer.from_crs(CRS.from_wkt(src_wkt), CRS.from_wkt(dst_wkt), always_xy=True)


def transformer(src: CRS | str, dst: CRS | str) -> Transformer:
    """A cached, ``always_xy`` pyproj transformer from ``src`` to ``dst``."""
    return _transformer(CRS.from_user_input(src).to_wkt(), CRS.from_user_input(dst).to_wkt())


def to_lonlat(crs: CRS | str, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Map coordinates in ``crs`` to WGS84 ``(lon, lat)`` degrees."""
    lon, lat = transformer(crs, WGS84).transform(np.asarray(x, float), np.asarray(y, float))
    return np.asarray(lon), np.asarray(lat)


def from_lonlat(crs: CRS | str, lon: np.ndarray | float, lat: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 ``(lon, lat)`` degrees to map coordinates in ``crs``."""
    x, y = transformer(WGS84, crs).transform(np.asarray(lon, float), np.asarray(lat, float))
    return np.asarray(x), np.asarray(y)


def pixel_to_map(transform: Affine, px: np.ndarray | float, py: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel ``(x, y)`` (corner-origin) to map coordinates through an affine transform."""
    px, py = np.asarray(px, float), np.asarray(py, float)
    a, b, c, d, e, f = transform.a, transform.b, transform.c, transform.d, transform.e, transform.f
    return a * px + b * py + c, d * px + e * py + f


def map_to_pixel(transform: Affine, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Map coordinates to pixel ``(x, y)`` (corner-origin) through the inverse affine transform."""
    return pixel_to_map(~transform, x, y)


def pixel_to_lonlat(
    transform: Affine, crs: CRS | str, px: np.ndarray | float, py: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel ``(x, y)`` of a georeferenced image to WGS84 ``(lon, lat)``."""
    x, y = pixel_to_map(transform, px, py)
    return to_lonlat(crs, x, y)


def lonlat_to_pixel(
    transform: Affine, crs: CRS | str, lon: np.ndarray | float, lat: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 ``(lon, lat)`` to pixel ``(x, y)`` of a georeferenced image."""
    x, y = from_lonlat(crs, lon, lat)
    return map_to_pixel(transform, x, y)


@lru_cache(maxsize=32)
def local_transformer(lat: float, lon: float) -> Transformer:
    """WGS84 -> azimuthal-equidistant metres centred on ``(lat, lon)`` (distances from the centre are true).

    Cached: making one costs tens of ms, which would land on the latency of a photo."""
    aeqd = CRS.from_proj4(f"+proj=aeqd +lat_0={lat} +lon_0={lon} +datum=WGS84 +units=m +no_defs")
    return Transformer.from_crs(WGS84, aeqd, always_xy=True)


def quads_meet_disc(quads: np.ndarray, radius: float) -> np.ndarray:
    """(T,) whether each convex quad (T, 4, 2), in metres centred on a disc, meets that disc of ``radius``."""
    a = quads
    b = np.roll(quads, -1, axis=1)
    ab = b - a
    # the centre is inside: it lies on the same side of every edge
    cross = ab[..., 0] * (-a[..., 1]) - ab[..., 1] * (-a[..., 0])
    inside = (cross >= 0).all(axis=1) | (cross <= 0).all(axis=1)
    # else: the nearest edge is within the radius
    t = np.clip(-(a * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    nearest = a + t[..., None] * ab
    dist = np.sqrt((nearest**2).sum(-1)).min(axis=1)
    return inside | (dist <= radius)


def distance_m(lon1: float, lat1: float, lon2: float, lat2: float) -> float:
    """Geodesic distance in metres on the WGS84 ellipsoid."""
    _, _, dist = GEOD.inv(lon1, lat1, lon2, lat2)
    return float(dist)


def xyz_ground_gsd(zoom: int, lat: float) -> float:
    """Ground resolution (m/px) of a 256-px Web-Mercator XYZ tile pyramid at ``zoom`` and latitude."""
    return 156543.03392 * math.cos(math.radians(lat)) / (2**zoom)


def zoom_for_gsd(gsd_m: float, lat: float, max_zoom: int = 23) -> int:
    """The lowest XYZ zoom whose ground GSD at ``lat`` is not coarser than ``gsd_m`` (capped at ``max_zoom``)."""
    if gsd_m <= 0:
        raise InvalidInputError(f"GSD must be positive, got {gsd_m}")
    z = math.ceil(math.log2(156543.03392 * math.cos(math.radians(lat)) / gsd_m) - 1e-9)
    return int(min(max(z, 0), max_zoom))
