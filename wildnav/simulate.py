"""Drone-flight simulator: photos rendered from a georeferenced raster (or a map folder) by a pinhole camera.

Geometry: each view has its own local metric frame, an azimuthal-equidistant projection centred on the
ground point under the camera (pyproj), in which :mod:`wildnav.camera` maps ground to pixels. A grid of
photo pixels is taken to the ground, through pyproj to the source's CRS and pixels, and a homography fitted
to those exact points warps only the window of the source under the footprint (read with rasterio at a
decimation matching the photo's ground resolution, so overviews are used) into the photo.

Photos are JPEGs with DJI EXIF + ``drone-dji`` XMP (:mod:`wildnav.exif_writer`); ``truth.csv`` beside them
holds the true pose. Everything is seeded: the same arguments give the same bytes.
"""

from __future__ import annotations

import csv
import itertools
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rasterio
from affine import Affine
from pyproj import CRS
from rasterio.enums import Resampling
from rasterio.windows import Window

from wildnav.atomic import atomic_open
from wildnav.camera import CameraModel, CameraPose, camera_preset, footprint, image_to_ground
from wildnav.errors import InvalidInputError, MapFormatError, SourceError
from wildnav.exif_writer import DroneTags, write_drone_jpeg
from wildnav.geo import GEOD, WGS84, transformer
from wildnav.mapformat import MANIFEST_NAME, MapFolder, is_bundle_file, require_full_imagery
from wildnav.photometric import LEVELS, apply_photometric, draw_params

log = logging.getLogger(__name__)

TRUTH_NAME = "truth.csv"
TRUTH_COLUMNS = (
    "filename", "latitude", "longitude", "altitude_m", "heading_deg", "pitch_deg", "roll_deg",
    "recorded_heading_deg", "recorded_pitch_deg", "recorded_roll_deg", "center_latitude", "center_longitude",
    "gsd_m", "valid_fraction", "photometric", "jpeg_quality",
)
PATH_KINDS = ("lawnmower", "random")
# camera preset -> (EXIF make, EXIF model, physical focal length in mm)
CAMERA_IDENTITY: dict[str, tuple[str, str, float]] = {
    "h20t": ("DJI", "ZH20T", 4.5),
    "h20t-small": ("DJI", "ZH20T", 4.5),
    "mavic3": ("DJI", "L2D-20c", 12.29),
    "phantom4": ("DJI", "FC6310", 8.8),
}
FLIGHT_START = datetime(2022, 6, 15, 10, 0, 0)


# ---------------------------------------------------------------------------------------------------------
# Sources: a raster file or a map folder's tiles, read by window at a chosen resolution
# ---------------------------------------------------------------------------------------------------------


class GeoSource:
    """Read-only access to georeferenced RGB imagery: one raster file, or all tiles of a map folder."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._datasets: list[Any] = []
        try:
            if self.path.is_dir():
                if not (self.path / MANIFEST_NAME).is_file():
                    raise MapFormatError(f"{self.path} is not a map folder ({MANIFEST_NAME} is missing)")
                folder = MapFolder(self.path)
                manifest = folder.load()
                if not manifest.tiles:
                    raise MapFormatError(f"map {self.path} has no tiles")

                require_full_imagery(folder, manifest, "rendering views from a map (simulate --map, forecast)")
                self._datasets = [rasterio.open(folder.tile_path(t)) for t in manifest.tiles]
                self.crs = CRS.from_user_input(manifest.crs)
            else:
                if not self.path.is_file():
                    raise SourceError(f"raster {self.path} does not exist")

                if is_bundle_file(self.path):
                    raise MapFormatError(
                        f"rendering views from a map (simulate --map, forecast) needs a map folder with its tile "
                        f"imagery, not the bundle file {self.path}; use the full map folder, or unpack a bundle "
                        "packed with --tiles full (tilegen unpack)")
                self._datasets = [rasterio.open(self.path)]
                if self._datasets[0].crs is None:
                    raise SourceError(f"raster {self.path} has no CRS")
                self.crs = CRS.from_user_input(self._datasets[0].crs)
        except rasterio.errors.RasterioIOError as exc:
            self.close()
            raise SourceError(f"cannot read {self.path}: {exc}") from exc
        except Exception:
            self.close()
            raise
        ds0 = self._datasets[0]
        self.res = float(abs(ds0.transform.a))
        lefts, bottoms, rights, tops = zip(*(d.bounds for d in self._datasets), strict=True)
        self.bounds = (min(lefts), min(bottoms), max(rights), max(tops))
        cx, cy = (self.bounds[0] + self.bounds[2]) / 2, (self.bounds[1] + self.bounds[3]) / 2
        lon, lat = transformer(self.crs, WGS84).transform([cx, cx + self.res, cx], [cy, cy, cy + self.res])
        self.center_lonlat = (float(lon[0]), float(lat[0]))
        gx = GEOD.inv(lon[0], lat[0], lon[1], lat[1])[2]
        gy = GEOD.inv(lon[0], lat[0], lon[2], lat[2])[2]
        self.gsd_m = float((gx + gy) / 2)  # metres on the ground per source pixel, near the centre

    def __enter__(self) -> GeoSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for d in self._datasets:
            d.close()
        self._datasets = []

    def read(self, x: np.ndarray, y: np.ndarray, decim: float) -> tuple[np.ndarray, np.ndarray, Affine]:
        """Pixels covering map points ``x, y`` (plus a margin), decimated by ``decim``.

        Returns ``(rgb HxWx3 uint8, valid HxW bool, transform)`` where ``transform`` maps array pixel
        (corner-origin) coordinates to map coordinates.
        """
        pad = 3 * self.res * max(decim, 1.0)
        left, right = float(np.min(x)) - pad, float(np.max(x)) + pad
        bottom, top = float(np.min(y)) - pad, float(np.max(y)) + pad
        step = self.res * decim
        # Output grid aligned to the first dataset's pixel grid (all tiles of a map share it).
        t0 = self._datasets[0].transform
        c0 = math.floor((left - t0.c) / step)
        r0 = math.floor((t0.f - top) / step)
        c1 = math.ceil((right - t0.c) / step)
        r1 = math.ceil((t0.f - bottom) / step)
        out_w, out_h = max(1, c1 - c0), max(1, r1 - r0)
        out_t = Affine(step, 0, t0.c + c0 * step, 0, -step, t0.f - r0 * step)
        rgb = np.zeros((out_h, out_w, 3), np.uint8)
        valid = np.zeros((out_h, out_w), bool)
        ob = (out_t.c, out_t.f - out_h * step, out_t.c + out_w * step, out_t.f)
        for ds in self._datasets:
            b = ds.bounds
            if b.right <= ob[0] or b.left >= ob[2] or b.top <= ob[1] or b.bottom >= ob[3]:
                continue
            # the part of the output grid this dataset covers, in whole output pixels
            oc0 = max(0, math.ceil((b.left - out_t.c) / step - 1e-6))
            oc1 = min(out_w, math.floor((b.right - out_t.c) / step + 1e-6))
            or0 = max(0, math.ceil((out_t.f - b.top) / step - 1e-6))
            or1 = min(out_h, math.floor((out_t.f - b.bottom) / step + 1e-6))
            if oc1 <= oc0 or or1 <= or0:
                continue
            sub_l, sub_t = out_t.c + oc0 * step, out_t.f - or0 * step
            win = Window((sub_l - ds.transform.c) / ds.transform.a, (ds.transform.f - sub_t) / -ds.transform.e,
                         (oc1 - oc0) * step / ds.transform.a, (or1 - or0) * step / -ds.transform.e)
            shape = (or1 - or0, oc1 - oc0)
            resampling = Resampling.average if decim > 1.01 else Resampling.nearest
            try:
                bands = [1, 2, 3] if ds.count >= 3 else [1, 1, 1]
                arr = ds.read(bands, window=win, out_shape=(3, *shape), resampling=resampling)
                mask = ds.read_masks(1, window=win, out_shape=shape, resampling=Resampling.nearest) > 0
            except rasterio.errors.RasterioError as exc:
                raise SourceError(f"cannot read {ds.name}: {exc}") from exc
            if arr.dtype != np.uint8:
                arr = np.clip(arr, 0, 255).astype(np.uint8)
            dst_rgb = rgb[or0:or1, oc0:oc1]
            dst_valid = valid[or0:or1, oc0:oc1]
            take = mask & ~dst_valid
            dst_rgb[take] = np.moveaxis(arr, 0, -1)[take]
            dst_valid |= take
        return rgb, valid, out_t


# ---------------------------------------------------------------------------------------------------------
# Rendering one view
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ViewPose:
    """A camera over the ground: position in WGS84, height above the ground, attitude (see wildnav.camera)."""

    lon: float
    lat: float
    altitude_m: float
    heading_deg: float = 0.0
    pitch_deg: float = -90.0
    roll_deg: float = 0.0

    def camera_pose(self) -> CameraPose:
        """The pose in the view's local frame (:func:`local_crs`), whose origin is the nadir point."""
        return CameraPose(0.0, 0.0, self.altitude_m, self.heading_deg, self.pitch_deg, self.roll_deg)


def local_crs(lon: float, lat: float) -> CRS:
    """The metric ENU-like frame of a view: azimuthal equidistant centred on ``(lon, lat)``."""
    return CRS.from_proj4(f"+proj=aeqd +lat_0={lat:.10f} +lon_0={lon:.10f} +datum=WGS84 +units=m +no_defs")


@dataclass
class RenderedView:
    image: np.ndarray  # HxWx3 uint8 RGB
    valid: np.ndarray  # HxW bool: pixels that saw the source
    gsd_m: float  # ground metres per photo pixel at the nadir
    center_lonlat: tuple[float, float]  # ground point seen by the image centre
    fit_residual_px: float  # max error of the fitted homography on the exact grid, in source pixels


def photo_pixels_to_map(camera: CameraModel, view: ViewPose, crs: CRS, u: np.ndarray,
                        v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact map coordinates (in ``crs``) of the ground seen by photo pixels ``(u, v)``."""
    en = image_to_ground(camera, view.camera_pose(), u, v)
    return transformer(local_crs(view.lon, view.lat), crs).transform(en[:, 0], en[:, 1])


def render_view(source: GeoSource, camera: CameraModel, view: ViewPose, grid: int = 9) -> RenderedView:
    """Render the photo ``camera`` takes from ``view`` over ``source`` (flat ground)."""
    gu, gv = np.meshgrid(np.linspace(0, camera.width, grid), np.linspace(0, camera.height, grid))
    gu, gv = gu.ravel(), gv.ravel()
    mx, my = photo_pixels_to_map(camera, view, source.crs, gu, gv)
    mx, my = np.asarray(mx), np.asarray(my)
    if not (np.all(np.isfinite(mx)) and np.all(np.isfinite(my))):
        raise InvalidInputError(
            f"the view (pitch {view.pitch_deg}, roll {view.roll_deg}) sees above the horizon; keep it near nadir"
        )
    gsd = view.altitude_m / camera.fx
    decim = gsd / source.gsd_m
    decim = decim if decim > 1.2 else 1.0
    rgb, valid, t = source.read(mx, my, decim)
    # array index coordinates (pixel centres at integers) of the exact ground points
    inv = ~t
    ax = inv.a * mx + inv.b * my + inv.c - 0.5
    ay = inv.d * mx + inv.e * my + inv.f - 0.5
    src = np.column_stack([gu, gv]).astype(np.float64)
    dst = np.column_stack([ax, ay]).astype(np.float64)
    h, _ = cv2.findHomography(src, dst, 0)
    if h is None:
        raise InvalidInputError("degenerate view geometry")
    proj = cv2.perspectiveTransform(src[None], h)[0]
    residual = float(np.abs(proj - dst).max() * decim)
    shift = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]], float)  # output index -> photo pixel coordinate
    m = h @ shift
    size = (camera.width, camera.height)
    image = cv2.warpPerspective(rgb, m, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    vmask = cv2.warpPerspective(valid.astype(np.uint8), m, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    image[~vmask] = 0
    cx, cy = photo_pixels_to_map(camera, view, WGS84, np.array([camera.cx]), np.array([camera.cy]))
    return RenderedView(image, vmask, gsd, (float(np.ravel(cx)[0]), float(np.ravel(cy)[0])), residual)


# ---------------------------------------------------------------------------------------------------------
# Flight paths
# ---------------------------------------------------------------------------------------------------------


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


def _geojson_path(source: GeoSource, path: Path, count: int) -> list[Waypoint]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise InvalidInputError(
            f"--path must be lawnmower, random or a GeoJSON file; cannot read {path}: {exc}"
        ) from exc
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


@dataclass
class SimulatedPhoto:
    """One written photo and its true pose."""

    path: Path
    latitude: float
    longitude: float
    altitude_m: float
    heading_deg: float
    pitch_deg: float
    roll_deg: float
    recorded_heading_deg: float
    recorded_pitch_deg: float
    recorded_roll_deg: float
    center_latitude: float
    center_longitude: float
    gsd_m: float
    valid_fraction: float
    photometric: str
    jpeg_quality: int
    extra: dict[str, Any] = field(default_factory=dict)

    def truth_row(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("extra")
        d["filename"] = self.path.name
        d.pop("path")
        return {k: (f"{v:.9f}" if k in ("latitude", "longitude", "center_latitude", "center_longitude")
                    else f"{v:.4f}" if isinstance(v, float) else v) for k, v in d.items()}


def resolve_camera(name: str, width: int | None) -> CameraModel:
    """A preset camera, optionally resized to ``width`` pixels."""
    return camera_preset(name, width=width if width else None)


def simulate_flight(
    raster_or_map: str | Path,
    out_dir: str | Path,
    *,
    path: str = "lawnmower",
    count: int = 15,
    altitude_m: float = 120.0,
    camera: str = "h20t",
    width: int | None = 1024,
    heading_noise_deg: float = 5.0,
    heading_bias_deg: float = 0.0,
    tilt_noise_deg: float = 2.5,
    photometric: str = "mild",
    seed: int = 0,
    gps: bool = False,
    record_tilt: bool = False,
    ground_elevation_m: float = 25.0,
    progress: bool = False,
    waypoints: Sequence[Waypoint] | None = None,
) -> list[SimulatedPhoto]:
    """Simulate a flight over a raster or map folder; write ``DJI_0001.JPG``... and ``truth.csv`` in ``out_dir``.

    The true heading follows the path; the recorded heading (XMP ``GimbalYawDegree``) adds a constant
    ``heading_bias_deg`` and Gaussian noise of ``heading_noise_deg``. The true gimbal pitch/roll deviate
    from nadir by Gaussian ``tilt_noise_deg``; the XMP records the commanded ``-90.00`` / ``+0.00`` unless
    ``record_tilt``. ``gps`` adds the true position to EXIF GPS and the XMP.
    """
    if photometric not in LEVELS:
        raise InvalidInputError(f"--photometric must be one of {', '.join(LEVELS)}, got {photometric!r}")
    if not 1.0 <= altitude_m <= 5000.0:
        raise InvalidInputError(f"--altitude must be in [1, 5000] m, got {altitude_m}")
    if heading_noise_deg < 0 or tilt_noise_deg < 0:
        raise InvalidInputError("--heading-noise and --tilt-noise must be >= 0")
    if camera not in CAMERA_IDENTITY:
        raise InvalidInputError(f"unknown camera {camera!r}; choose from {sorted(CAMERA_IDENTITY)}")
    cam = resolve_camera(camera, width)
    make, model, focal_mm = CAMERA_IDENTITY[camera]
    focal_35 = round(cam.fx / math.hypot(cam.width, cam.height) * math.hypot(36.0, 24.0))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    photos: list[SimulatedPhoto] = []
    with GeoSource(raster_or_map) as source:
        wps = list(waypoints) if waypoints is not None else plan_path(
            source, path, count, cam, altitude_m, tilt_noise_deg, seed)
        it: Any = enumerate(wps)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, total=len(wps), desc="simulate", unit="photo")
        for i, wp in it:
            rng = np.random.default_rng([seed, i, 7])
            pitch = -90.0 + float(rng.normal(0, tilt_noise_deg)) if tilt_noise_deg else -90.0
            roll = float(rng.normal(0, tilt_noise_deg)) if tilt_noise_deg else 0.0
            alt = altitude_m if wp.altitude_m is None else wp.altitude_m
            view = ViewPose(wp.lon, wp.lat, alt, wp.heading_deg, pitch, roll)
            rendered = render_view(source, cam, view)
            params = draw_params(photometric, rng)
            image = apply_photometric(rendered.image, params, rendered.valid)
            rec_heading = wp.heading_deg + heading_bias_deg + float(rng.normal(0, heading_noise_deg))
            rec_pitch, rec_roll = (round(pitch, 1), round(roll, 1)) if record_tilt else (-90.0, 0.0)
            tags = DroneTags(
                make=make, model=model, focal_length_mm=focal_mm, focal_35mm=focal_35,
                taken=FLIGHT_START + timedelta(seconds=3 * i + seed % 1000),
                gimbal_yaw_deg=rec_heading, gimbal_pitch_deg=rec_pitch, gimbal_roll_deg=rec_roll,
                flight_yaw_deg=rec_heading, flight_pitch_deg=float(rng.normal(0, 2.0)),
                flight_roll_deg=float(rng.normal(0, 2.0)), relative_altitude_m=alt,
                absolute_altitude_m=alt + ground_elevation_m,
                latitude=wp.lat if gps else None, longitude=wp.lon if gps else None,
            )
            photo_path = out / f"DJI_{i + 1:04d}.JPG"
            write_drone_jpeg(photo_path, image, tags, params.jpeg_quality)
            photos.append(SimulatedPhoto(
                path=photo_path, latitude=wp.lat, longitude=wp.lon, altitude_m=alt,
                heading_deg=wp.heading_deg % 360, pitch_deg=pitch, roll_deg=roll,
                recorded_heading_deg=rec_heading % 360, recorded_pitch_deg=rec_pitch, recorded_roll_deg=rec_roll,
                center_latitude=rendered.center_lonlat[1], center_longitude=rendered.center_lonlat[0],
                gsd_m=rendered.gsd_m, valid_fraction=float(rendered.valid.mean()), photometric=photometric,
                jpeg_quality=params.jpeg_quality,
            ))
    write_truth(out / TRUTH_NAME, photos)
    log.info("simulated %d photos in %s", len(photos), out)
    return photos


def write_truth(path: str | Path, photos: Sequence[SimulatedPhoto]) -> Path:
    """``truth.csv``: one row per photo, columns :data:`TRUTH_COLUMNS`."""
    with atomic_open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(TRUTH_COLUMNS), lineterminator="\n")
        w.writeheader()
        for p in photos:
            w.writerow(p.truth_row())
    return Path(path)


def read_truth(path: str | Path) -> dict[str, dict[str, str]]:
    """``truth.csv`` as ``{filename: row}``."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise InvalidInputError(f"cannot read truth file {path}: {exc}") from exc
    if rows and not {"filename", "latitude", "longitude"} <= set(rows[0]):
        raise InvalidInputError(f"{path} lacks the filename, latitude, longitude columns")
    return {r["filename"]: r for r in rows}
