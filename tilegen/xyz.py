"""Remote sources (XYZ/WMTS templates, WMS GetMap): which source tiles an output tile needs, and rendering.

Web-Mercator tile math uses mercantile. An output tile fetches only the source tiles under its footprint
(padded by one source pixel for the resampling kernel), mosaics them in EPSG:3857 and warps them onto the
output grid with an alpha band, so holes stay masked.
"""

from __future__ import annotations

import math
import os
import re
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

import mercantile
import numpy as np
from affine import Affine
from pyproj import CRS
from rasterio.warp import reproject, transform_bounds

from tilegen.http import FetchConfig, Fetched, TileClient
from tilegen.render import RESAMPLING
from tilegen.sources import SourceSpec
from wildnav.errors import InvalidInputError

MAX_LAT = 85.0511287798066
WEB_MERCATOR = CRS.from_epsg(3857)


_ENV_TOKEN = re.compile(r"\{env:([A-Za-z_][A-Za-z0-9_]*)\}")


def expand_env(url: str) -> str:
    """Replace ``{env:NAME}`` by the environment variable NAME (API keys stay out of files and manifests)."""

    def sub(m: re.Match[str]) -> str:
        value = os.environ.get(m.group(1))
        if value is None:
            raise InvalidInputError(f"the source URL needs the environment variable {m.group(1)}, which is not set")
        return value

    return _ENV_TOKEN.sub(sub, url)


def tile_url(spec: SourceSpec, z: int, x: int, y: int) -> str:
    """The request URL of source tile ``z/x/y`` (XYZ row order) for ``spec``."""
    base = expand_env(spec.url)
    if spec.kind == "wms":
        return wms_url(base, mercantile.xy_bounds(x, y, z))
    y_tms = (1 << z) - 1 - y
    url = base.replace("{z}", str(z)).replace("{x}", str(x)).replace("{-y}", str(y_tms))
    return url.replace("{y}", str(y_tms if spec.tms else y))


def wms_url(base: str, bounds: mercantile.Bbox, size: int = 256) -> str:
    """A WMS GetMap request for ``bounds`` in EPSG:3857; the user's parameters (LAYERS, FORMAT...) are kept."""
    parts = urlsplit(base)
    params = dict(parse_qsl(parts.query, keep_blank_values=True))
    keys = {k.lower(): k for k in params}
    version = params.get(keys.get("version", ""), "1.3.0")

    def put(name: str, value: str, override: bool = True) -> None:
        key = keys.get(name.lower(), name.upper())
        if override or key not in params:
            params[key] = value

    put("service", "WMS")
    put("request", "GetMap")
    put("version", version, override=False)
    put("styles", "", override=False)
    put("format", "image/jpeg", override=False)
    put("srs" if version.startswith("1.1") else "crs", "EPSG:3857")
    put("bbox", f"{bounds.left!r},{bounds.bottom!r},{bounds.right!r},{bounds.top!r}")
    put("width", str(size))
    put("height", str(size))
    return urlunsplit((parts.scheme, parts.netloc, parts.path, urlencode(params), parts.fragment))


def output_tile_xyz(
    crs: CRS | str, transform: Affine, width: int, height: int, zoom: int | None
) -> list[tuple[int, int, int]]:
    """Source tiles ``(x, y, z)`` under an output tile, padded by one source pixel."""
    if zoom is None:
        return []
    t = transform
    bounds = (t.c, t.f + t.e * height, t.c + t.a * width, t.f)
    left, bottom, right, top = transform_bounds(CRS.from_user_input(crs), WEB_MERCATOR, *bounds, densify_pts=21)
    pad = 2 * math.pi * 6378137.0 / (256 * (1 << zoom))
    w, n = mercantile.lnglat(left - pad, top + pad)
    e, s = mercantile.lnglat(right + pad, bottom - pad)
    n, s = min(n, MAX_LAT - 1e-9), max(s, -MAX_LAT + 1e-9)
    nw = mercantile.tile(w, n, zoom)
    se = mercantile.tile(min(e, 180 - 1e-9), s, zoom)
    return [(x, y, zoom) for y in range(nw.y, se.y + 1) for x in range(nw.x, se.x + 1)]


@lru_cache(maxsize=32)
def _client(spec: SourceSpec, config: FetchConfig) -> TileClient:
    """One client per source and settings in this process (shares the session and the host limiter)."""
    return TileClient(
        spec.cache_name,
        config,
        host=spec.host,
        max_connections=spec.max_connections,
        placeholder_sha256=spec.placeholder_sha256,
    )


def render_remote(
    spec: SourceSpec,
    zoom: int | None,
    crs: CRS | str,
    transform: Affine,
    width: int,
    height: int,
    resampling: str,
    config: FetchConfig,
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Fetch the source tiles under one output tile and warp them onto it: ``(rgb, valid, stats)``."""
    tiles = output_tile_xyz(crs, transform, width, height, zoom)
    client = _client(spec, config)
    workers = max(1, config.max_connections or spec.max_connections)

    def get(t: tuple[int, int, int]) -> Fetched:
        x, y, z = t
        return client.get(tile_url(spec, z, x, y), z, x, y)

    with ThreadPoolExecutor(max_workers=workers) as pool:
        fetched = list(pool.map(get, tiles))
    stats: dict[str, Any] = {
        "fetched": sum(1 for f in fetched if not f.from_cache),
        "from_cache": sum(1 for f in fetched if f.from_cache),
        "holes": sum(1 for f in fetched if f.status == "hole"),
    }
    xs = sorted({t[0] for t in tiles})
    ys = sorted({t[1] for t in tiles})
    size = next((f.image.size[0] for f in fetched if f.image is not None), 256)
    mosaic = np.zeros((4, len(ys) * size, len(xs) * size), np.uint8)
    for (x, y, _), f in zip(tiles, fetched, strict=True):
        if f.image is None:
            continue
        img = f.image if f.image.size == (size, size) else f.image.resize((size, size))
        r0, c0 = (y - ys[0]) * size, (x - xs[0]) * size
        mosaic[:, r0 : r0 + size, c0 : c0 + size] = np.asarray(img).transpose(2, 0, 1)
    rgb = np.zeros((3, height, width), np.uint8)
    if not mosaic[3].any():
        return rgb, np.zeros((height, width), bool), stats
    b = mercantile.xy_bounds(xs[0], ys[0], zoom)
    res = (b.right - b.left) / size
    src_transform = Affine(res, 0.0, b.left, 0.0, -res, b.top)
    dst = np.zeros((4, height, width), np.uint8)
    reproject(
        mosaic,
        dst,
        src_transform=src_transform,
        src_crs=WEB_MERCATOR,
        dst_transform=transform,
        dst_crs=CRS.from_user_input(crs),
        resampling=RESAMPLING[resampling],
        src_alpha=4,
        dst_alpha=4,
    )
    valid = dst[3] > 127
    rgb[:, valid] = dst[:3, valid]
    return rgb, valid, stats
