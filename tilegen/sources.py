"""Imagery sources: parse a ``--source`` argument into a picklable :class:`SourceSpec`.

A source is a raster file (anything rasterio opens, any CRS), a folder or glob of rasters (mosaicked, the
earlier ones win and later ones fill their gaps), an XYZ/WMTS URL template with ``{z}``, ``{x}`` and
``{y}`` (or ``{-y}`` for TMS row order), a WMS GetMap base URL (``wms:`` prefix or a URL with
``service=WMS``), or the name of a registered provider (see :mod:`tilegen.providers`).
"""

from __future__ import annotations

import glob
import hashlib
import math
import re
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import rasterio
from pyproj import CRS
from rasterio.errors import RasterioError
from rasterio.warp import transform_bounds

from tilegen.providers import Provider
from wildnav.errors import InvalidInputError, SourceError
from wildnav.geo import transformer

RASTER_SUFFIXES = (".tif", ".tiff", ".vrt", ".jp2", ".img", ".png", ".jpg", ".jpeg")
_XYZ_TOKENS = re.compile(r"\{(z|x|y|-y)\}")


@dataclass(frozen=True)
class RasterFile:
    """What planning needs to know about one local raster."""

    path: str
    crs: str  # WKT
    bounds: tuple[float, float, float, float]  # native CRS
    width: int
    height: int
    res: tuple[float, float]
    stretch: tuple[float, float] | None = None  # (low, high) mapped to 0..255 for non-8-bit rasters


@dataclass(frozen=True)
class SourceSpec:
    """One imagery source, as a picklable value (no open files or sessions)."""

    kind: str  # "raster", "xyz" or "wms"
    text: str  # the argument as the user gave it
    files: tuple[RasterFile, ...] = ()
    url: str = ""
    cache_name: str = ""  # folder name under the tile cache
    tms: bool = False
    min_zoom: int = 0
    max_zoom: int = 23
    attribution: str = ""
    licence: str = ""
    max_connections: int = 2
    placeholder_sha256: tuple[str, ...] = ()
    provider: str = ""

    @property
    def is_remote(self) -> bool:
        return self.kind in ("xyz", "wms")

    @property
    def host(self) -> str:
        return urlsplit(self.url).netloc

    def describe(self) -> dict[str, object]:
        """JSON summary for the manifest (no secrets: query strings are dropped from URLs)."""
        d: dict[str, object] = {"kind": self.kind, "source": _redact(self.text)}
        if self.kind == "raster":
            d["files"] = [f.path for f in self.files]
        else:
            d["url"] = _redact(self.url)
            d["tms"] = self.tms
            d["max_zoom"] = self.max_zoom
        if self.provider:
            d["provider"] = self.provider
        d["attribution"] = self.attribution
        d["licence"] = self.licence
        return d


def _redact(text: str) -> str:
    """Drop query-string values that look like credentials."""
    return re.sub(r"((?:api[_-]?key|key|token|access_token|apikey)=)[^&]+", r"\1***", text, flags=re.I)


def cache_name_for(url: str) -> str:
    """A filesystem-safe cache folder name for a URL template: host plus a short hash."""
    host = re.sub(r"[^A-Za-z0-9.-]+", "_", urlsplit(url).netloc) or "local"
    return f"{host}-{hashlib.sha256(url.encode()).hexdigest()[:10]}"


def inspect_raster(path: str | Path) -> RasterFile:
    """Open a raster, check it is georeferenced, and return its planning info."""
    p = str(path)
    try:
        with rasterio.open(p) as ds:
            if ds.crs is None:
                raise InvalidInputError(f"raster {p} has no CRS (georeference it first, e.g. gdal_edit.py -a_srs)")
            if ds.transform.is_identity:
                raise InvalidInputError(f"raster {p} has no geotransform")
            return RasterFile(
                path=p,
                crs=ds.crs.to_wkt(),
                bounds=tuple(ds.bounds),  # type: ignore[arg-type]
                width=ds.width,
                height=ds.height,
                res=(abs(ds.transform.a), abs(ds.transform.e)),
                stretch=None if ds.dtypes[0] == "uint8" else _stretch(ds),
            )
    except RasterioError as exc:
        raise SourceError(f"cannot read raster {p}: {exc}") from exc


def _stretch(ds: rasterio.io.DatasetReader, max_side: int = 512) -> tuple[float, float]:
    """2nd and 98th percentile of a decimated read of the valid pixels: one stretch for every tile."""
    import numpy as np

    scale = max(1.0, max(ds.width, ds.height) / max_side)
    shape = (max(1, int(ds.height / scale)), max(1, int(ds.width / scale)))
    data = ds.read(out_shape=(ds.count, *shape), masked=True)
    vals = data.compressed().astype(float) if np.ma.isMaskedArray(data) else data.ravel().astype(float)
    if vals.size == 0:
        return 0.0, 255.0
    lo, hi = float(np.percentile(vals, 2)), float(np.percentile(vals, 98))
    return (lo, hi) if hi > lo else (lo, lo + 1.0)


def _expand_local(text: str) -> list[str]:
    p = Path(text).expanduser()
    if p.is_dir():
        files = sorted(str(f) for f in p.iterdir() if f.suffix.lower() in RASTER_SUFFIXES and f.is_file())
        if not files:
            raise InvalidInputError(f"folder {p} holds no rasters ({', '.join(RASTER_SUFFIXES)})")
        return files
    if p.is_file():
        return [str(p)]
    if any(ch in text for ch in "*?["):
        files = sorted(f for f in glob.glob(str(p), recursive=True) if Path(f).is_file())  # noqa: PTH207
        if not files:
            raise InvalidInputError(f"glob {text!r} matches no files")
        return files
    raise InvalidInputError(f"source {text!r} is not a file, folder, glob, URL template or known provider")


def check_template(url: str) -> None:
    """Raise unless an XYZ template has ``{z}``, ``{x}`` and ``{y}`` (or ``{-y}``)."""
    tokens = set(_XYZ_TOKENS.findall(url))
    if "z" not in tokens or "x" not in tokens or not ({"y", "-y"} & tokens):
        raise InvalidInputError(f"URL template {url!r} needs {{z}}, {{x}} and {{y}} (or {{-y}}) placeholders")


def _is_wms(text: str) -> bool:
    low = text.lower()
    return low.startswith("wms:") or ("service=wms" in low) or ("request=getmap" in low)


def parse_source(
    text: str,
    registry: dict[str, Provider] | None = None,
    *,
    tms: bool = False,
    allow_restricted: bool = False,
    placeholders: tuple[str, ...] = (),
) -> SourceSpec:
    """Turn a ``--source`` argument into a :class:`SourceSpec` (raising one clear error when wrong)."""
    registry = registry or {}
    text = text.strip()
    if not text:
        raise InvalidInputError("empty --source")
    name = text.removeprefix("provider:")
    if name in registry:
        prov = registry[name]
        if not prov.offline_allowed and not allow_restricted:
            why = f" ({prov.note})" if prov.note else ""
            raise InvalidInputError(
                f"provider {name!r} does not allow bulk or offline copies{why}; see {prov.terms_url or 'its terms'}"
            )
        if prov.kind == "xyz":
            check_template(prov.url)
        return SourceSpec(
            kind=prov.kind,
            text=text,
            url=prov.url,
            cache_name=name,
            tms=prov.tms or tms,
            min_zoom=prov.min_zoom,
            max_zoom=prov.max_zoom,
            attribution=prov.attribution,
            licence=prov.licence,
            max_connections=max(1, prov.max_connections),
            placeholder_sha256=tuple(prov.placeholder_sha256) + tuple(placeholders),
            provider=name,
        )
    if _is_wms(text):
        url = text[4:] if text.lower().startswith("wms:") else text
        if not url.lower().startswith(("http://", "https://")):
            raise InvalidInputError(f"WMS source {text!r} must be an http(s) GetMap base URL")
        if "layers=" not in url.lower():
            raise InvalidInputError(f"WMS URL {url!r} needs a LAYERS= parameter")
        return SourceSpec(
            kind="wms", text=text, url=url, cache_name=cache_name_for(url), placeholder_sha256=tuple(placeholders)
        )
    if text.lower().startswith(("http://", "https://")):
        check_template(text)
        return SourceSpec(
            kind="xyz",
            text=text,
            url=text,
            cache_name=cache_name_for(text),
            tms=tms or "{-y}" in text,
            placeholder_sha256=tuple(placeholders),
        )
    files = tuple(inspect_raster(f) for f in _expand_local(text))
    return SourceSpec(kind="raster", text=text, files=files)


def raster_bounds_in(f: RasterFile, crs: CRS | str) -> tuple[float, float, float, float]:
    """A raster's footprint as (left, bottom, right, top) in ``crs`` (densified)."""
    dst = CRS.from_user_input(crs)
    src = CRS.from_wkt(f.crs)
    if src == dst:
        return f.bounds
    return tuple(transform_bounds(src, dst, *f.bounds, densify_pts=21))  # type: ignore[return-value]


def native_ground_gsd(f: RasterFile, crs: CRS | str) -> float:
    """The raster's pixel size at its centre, measured in the output CRS (finer of the two axes)."""
    src = CRS.from_wkt(f.crs)
    left, bottom, right, top = f.bounds
    cx, cy = (left + right) / 2, (bottom + top) / 2
    rx, ry = f.res
    tr = transformer(src, crs)
    xs, ys = tr.transform([cx, cx + rx, cx], [cy, cy, cy - ry])
    dx = math.hypot(xs[1] - xs[0], ys[1] - ys[0])
    dy = math.hypot(xs[2] - xs[0], ys[2] - ys[0])
    return min(dx, dy)
