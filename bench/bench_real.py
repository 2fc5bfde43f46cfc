"""Benchmark on real imagery (issue 14): real satellite mosaics and a real cross-acquisition UAV photo.

    .venv/bin/python -m bench real                              # every area and condition
    .venv/bin/python -m bench real -- --quick                   # one area, 8 views per condition
    .venv/bin/python bench/bench_real.py --areas ontario-rural --conditions native,fine --views 12
    .venv/bin/python bench/bench_real.py --extractors aliked,disk,sift

From Python (what to call while tuning the localizer; returns the rows, prints and records nothing)::

    from bench.bench_real import run_real
    rows = run_real({"max_work_pixels": 0}, areas=["ontario-rural"], conditions=["fine", "repro"], views=8)
    for r in rows: print(r.summary())

The data is read from ``../shared/data/real/`` (``$WILDNAV_SHARED_DATA/real``); without it the benchmark
prints why and exits 0. Nothing of it is copied into the repository: maps, degraded rasters and rendered
views are cached under ``bench/out/real/`` (git-ignored), each in a folder keyed by a hash of the parameters
that made it, so a re-run only localizes again.

Per area (``areas/*.tif``, EPSG:3857 mosaics), the views are H20T-like wide photos (1024 px, 82.9 deg
diagonal) rendered by ``wildnav.simulate`` from the ORIGINAL raster, at a random height of 80-150 m per view,
with strong photometric change (exposure, contrast, gamma, white balance, saturation, hue, cloud shadows,
vignetting, blur, noise, JPEG 60-85; ``wildnav.simulate`` has no seasonal change or sun-cast shadows yet),
compass noise (5 deg) plus a bias (+8 deg), and an unrecorded tilt (3 deg sd on pitch and roll; the XMP says
nadir). Half of them are a short flight (a straight line at 12 m/s, a photo every 2 s, turning back at the
edge), half random views. 30 % of the views (chosen at random) are localized without heading: their
gimbal and flight yaw are removed from the metadata before the call. All views lie inside a central square
of ``VIEW_BOX_M`` (the fine map's extent). Conditions:

* ``native``: the map built by ``tilegen.build.build_map`` at the raster's native ground GSD, whole area;
* ``fine``: the same views against the central square built at ``--gsd 0.13`` (the issue's failure case);
* ``degraded``: the map built from the area blurred, colour-shifted, JPEG-compressed (q 40) and resampled to
  0.4 m/px (written with rasterio into ``bench/out/real/degraded/``, georeferencing and mask kept);
* ``low``: views from 40 m (same perturbations) over a central ``LOW_BOX_M`` square built at 0.15 m;
* ``nometa``: the native views with altitude and focal length removed from the metadata as well;
* ``fine-nometa``: the same views and metadata against the ``fine`` map (a 120 m photo covers ~0.9 tile widths);
* ``repro``: the issue's reproducible case, ``ontario-rural.tif`` built at ``--gsd 0.2`` and 20 views of
  ``wildnav simulate --path random --count 20 --altitude 220 --photometric strong --seed 5``;
* ``cross``: the real UAV photo of ``cross-acquisition/`` (with and without its focal length) against maps
  built from the same-acquisition orthophoto (``dop``) and the other acquisition's (``xdop``).

``degraded`` and ``cross`` run with every extractor of ``--extractors`` (caches added to the same map by
``wildnav.features.mapjob.compute_map_features``, i.e. ``tilegen features``); the others with the first one.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import logging
import math
import os
import statistics
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script
    sys.path.insert(0, str(ROOT))

from bench.common import WRONG_M, load_note, metres, pct, record  # noqa: E402

REAL = Path(os.environ.get("WILDNAV_SHARED_DATA", ROOT.parent / "shared" / "data")) / "real"
OUT = ROOT / "bench" / "out" / "real"
CONDITIONS = ("native", "fine", "degraded", "low", "nometa", "fine-nometa", "repro", "cross")
MULTI_EXTRACTOR = ("degraded", "cross")  # conditions measured with every extractor of --extractors
EXTRACTORS = ("aliked", "disk", "sift", "superpoint")
CAMERA = "h20t"
WIDTH = 1024
ALTITUDE_RANGE = (80.0, 150.0)
LOW_ALTITUDE = 40.0
FINE_GSD = 0.13
LOW_GSD = 0.15
DEGRADED_GSD = 0.4
REPRO_AREA, REPRO_GSD = "ontario-rural", 0.2
VIEW_BOX_M = 700.0  # views and the fine map: the central square of this side (clipped to the area)
LOW_BOX_M = 400.0  # the low map: the central square of this side
HEADING_NOISE_DEG = 5.0
HEADING_BIAS_DEG = 8.0
TILT_DEG = 3.0  # unrecorded pitch/roll noise (sd)
NO_HEADING_SHARE = 0.3
FLIGHT_SPEED, FLIGHT_INTERVAL = 12.0, 2.0
SEED = 14
DEFAULT_VIEWS = 10

log = logging.getLogger("bench.real")


# ---------------------------------------------------------------------------------------------------------
# caching
# ---------------------------------------------------------------------------------------------------------


def _key(params: dict[str, Any]) -> str:
    return hashlib.sha1(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()[:10]


@functools.lru_cache(maxsize=64)
def _content_id(path: Path, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _source_id(path: Path) -> dict[str, Any]:
    """What a cached map or view set was made from: the file's name and content (not its mtime: a copy or a
    re-provisioned data folder keeps its caches)."""
    st = path.stat()
    return {"name": path.name, "size": st.st_size, "sha256": _content_id(path, st.st_size, st.st_mtime_ns)}


def _local_box(source_path: Path, side_m: float | None) -> tuple[Any, tuple[float, float, float, float]]:
    """The raster's local metric frame (centred on it) and the central square of ``side_m`` in it (clipped)."""
    from wildnav.simulate import GeoSource, flyable_rect

    with GeoSource(source_path) as src:
        frame, (x0, y0, x1, y1) = flyable_rect(src, 0.0)
    if side_m is not None:
        h = side_m / 2.0
        x0, y0, x1, y1 = max(x0, -h), max(y0, -h), min(x1, h), min(y1, h)
    return frame, (x0, y0, x1, y1)


def _bbox_lonlat(frame: Any, box: tuple[float, float, float, float]) -> Any:
    from wildnav.geo import LngLatBbox, transformer

    x0, y0, x1, y1 = box
    lon, lat = transformer(frame, "EPSG:4326").transform([x0, x1, x0, x1], [y0, y0, y1, y1])
    return LngLatBbox(float(min(lon)), float(min(lat)), float(max(lon)), float(max(lat)))


# ---------------------------------------------------------------------------------------------------------
# maps
# ---------------------------------------------------------------------------------------------------------


@dataclass
class MapSpec:
    """One map to build: its source raster, GSD (None: native) and optional central square."""

    area: str
    label: str
    source: Path
    gsd: float | None = None
    box_m: float | None = None
    altitude: tuple[float, float] | None = None  # the flights it is for (None: tilegen build's default)
    camera: str | None = None

    @property
    def folder(self) -> Path:
        params = {"source": _source_id(self.source), "gsd": self.gsd, "box_m": self.box_m, "v": 1}
        return OUT / "maps" / self.area / f"{self.label}-{_key(params)}"


def spec_levels(spec: MapSpec, manifest: Any, base: str) -> list[str]:
    """The cache levels of ``base`` that ``tilegen build --features base`` writes for this map
    (wildnav.features.pyramid)."""
    from wildnav.features.pyramid import DEFAULT_ALTITUDE_M, DEFAULT_CAMERA, levels_for_flights

    return levels_for_flights(base, manifest.gsd_m, (manifest.tile_width, manifest.tile_height),
                              spec.altitude or DEFAULT_ALTITUDE_M, spec.camera or DEFAULT_CAMERA)


def _convert_old_caches(folder: Any, manifest: Any, name: str) -> Any:
    """A cached map whose ``name`` caches predate int8 descriptors (float16): converted as `tilegen features`
    converts them (the same keypoints, no re-extraction) and its index rebuilt. Returns the manifest."""
    from tilegen.cli.index import build_map_index
    from wildnav.features import get_extractor
    from wildnav.features.cache import cache_status
    from wildnav.features.mapjob import compute_map_features

    ext = get_extractor(name)
    if not manifest.tiles or cache_status(folder, manifest.tiles[0], ext) != "convertible":
        return manifest
    rep = compute_map_features(folder, manifest, ext)
    log.info("map %s: %d %s caches converted to %s; %s", folder.root.name, len(rep.converted), name,
             ext.conf["descriptor_dtype"], build_map_index(folder.root, name, progress=False))
    return folder.load()


def ensure_map(spec: MapSpec, extractors: list[str]) -> dict[str, Any]:
    """Build the map's tiles (once) and each extractor's caches at the levels ``tilegen build`` writes for it
    (once); returns the build info (cached), with ``levels``: the levels of each extractor."""
    from tilegen.build import build_map
    from tilegen.cli.index import build_map_index
    from wildnav.features import get_extractor
    from wildnav.features.mapjob import compute_map_features
    from wildnav.mapformat import MapFolder

    folder = MapFolder(spec.folder)
    info_path = spec.folder / "bench_build.json"
    info = json.loads(info_path.read_text()) if info_path.is_file() else {}
    if "tiles_s" not in info:
        bbox = None
        if spec.box_m is not None:
            bbox = _bbox_lonlat(*_local_box(spec.source, spec.box_m))
        t0 = time.perf_counter()
        rep = build_map([str(spec.source)], spec.folder, bbox=bbox, gsd=spec.gsd, features="none", workers=1,
                        offline=True, resume=True, progress=sys.stderr.isatty())
        if not rep.complete:
            raise RuntimeError(f"tilegen build of {spec.folder.name} is incomplete")
        info["tiles_s"] = round(time.perf_counter() - t0, 1)
    manifest = folder.load()
    info["tiles"] = len(manifest.tiles)
    info["gsd_m"] = manifest.gsd_m
    info["levels"] = {base: spec_levels(spec, manifest, base) for base in extractors}
    for name in [level for base in extractors for level in info["levels"][base]]:
        if name in info.get("features_s", {}):
            manifest = _convert_old_caches(folder, manifest, name)
            continue
        rep = compute_map_features(folder, manifest, get_extractor(name), progress=sys.stderr.isatty())
        if rep.failed:
            raise RuntimeError(f"{name} caches of {spec.folder.name}: {len(rep.failed)} tiles failed")
        build_map_index(spec.folder, name, progress=False)  # as `tilegen build --features` does
        info.setdefault("features_s", {})[name] = round(rep.seconds, 1)
        info.setdefault("features_load", {})[name] = round(os.getloadavg()[0], 1)
        manifest = folder.load()
        log.info("map %s: %s caches of %d tiles in %.0f s", spec.folder.name, name, len(manifest.tiles), rep.seconds)
    from wildnav.atomic import write_json_atomic

    write_json_atomic(info_path, info)
    return info


def degraded_raster(source: Path, gsd_m: float = DEGRADED_GSD, seed: int = 0) -> Path:
    """The area blurred, colour-shifted, resampled to ``gsd_m`` ground metres per pixel and JPEG-compressed.

    Written with rasterio (same CRS, transform scaled to the new size, mask kept) under bench/out/real/degraded/.
    """
    import cv2
    import rasterio
    from affine import Affine

    from wildnav.geo import to_lonlat

    out = OUT / "degraded" / f"{source.stem}-{_key({'source': _source_id(source), 'gsd': gsd_m, 'seed': seed})}.tif"
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    with rasterio.open(source) as src:
        rgb = np.moveaxis(src.read([1, 2, 3]), 0, -1)
        mask = src.dataset_mask()
        cx, cy = src.xy(src.height // 2, src.width // 2)
        _, lat = to_lonlat(src.crs.to_string(), cx, cy)
        ground_res = abs(src.transform.a) * math.cos(math.radians(float(lat)))  # EPSG:3857 metres are stretched
        factor = gsd_m / ground_res
        w, h = max(1, round(src.width / factor)), max(1, round(src.height / factor))
        profile = {"driver": "GTiff", "width": w, "height": h, "count": 3, "dtype": "uint8", "crs": src.crs,
                   "transform": src.transform @ Affine.scale(src.width / w, src.height / h), "tiled": True,
                   "compress": "deflate"}
    f = cv2.GaussianBlur(rgb.astype(np.float32) / 255.0, (0, 0), 1.2)
    f = np.clip(f * np.array([1.08, 0.97, 0.88], np.float32) + 0.03, 0, 1) ** 1.15  # warm cast, darker mids
    grey = f.mean(axis=2, keepdims=True)
    f = np.clip(grey + 0.75 * (f - grey), 0, 1)  # less saturated
    f = cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA)
    f = f + rng.normal(0, 0.01, f.shape).astype(np.float32)
    small = (np.clip(f, 0, 1) * 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 40])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    small = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    valid = cv2.resize((mask > 0).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.99
    tmp = out.with_suffix(".partial.tif")
    with rasterio.open(tmp, "w", **profile) as dst:
        dst.write(np.moveaxis(small, -1, 0))
        dst.write_mask(valid.astype(np.uint8) * 255)
    tmp.replace(out)
    return out


# ---------------------------------------------------------------------------------------------------------
# views
# ---------------------------------------------------------------------------------------------------------


@dataclass
class ViewSet:
    """Rendered photos with their truth and per-photo flags (``no_heading``)."""

    folder: Path
    photos: list[Path]
    no_heading: dict[str, bool]
    truth: dict[str, Any]


def _waypoints(source: Path, count: int, altitudes: tuple[float, float], box_m: float, seed: int) -> list[Any]:
    """Half a short straight flight (turning back at the box's edge), half random views, inside the box."""
    from wildnav.camera import camera_preset
    from wildnav.geo import transformer
    from wildnav.simulate import Waypoint, footprint_radius_m

    frame, (x0, y0, x1, y1) = _local_box(source, box_m)
    margin = footprint_radius_m(camera_preset(CAMERA, width=WIDTH), altitudes[1], 3 * TILT_DEG) + 5.0
    x0, y0, x1, y1 = x0 + margin, y0 + margin, x1 - margin, y1 - margin
    if x1 <= x0 or y1 <= y0:
        raise RuntimeError(f"{source.name}: no room for {altitudes[1]:.0f} m views inside {box_m:.0f} m")
    rng = np.random.default_rng(seed)
    n_flight = count // 2
    pts: list[tuple[float, float, float, float]] = []
    e, n = rng.uniform(x0, x1), rng.uniform(y0, y1)
    course = rng.uniform(0, 360)
    for _ in range(n_flight):
        pts.append((e, n, (course + rng.normal(0, 3.0)) % 360, rng.uniform(*altitudes)))
        step = FLIGHT_SPEED * FLIGHT_INTERVAL
        ne, nn = e + step * math.sin(math.radians(course)), n + step * math.cos(math.radians(course))
        if not (x0 <= ne <= x1 and y0 <= nn <= y1):
            course = (course + 180.0) % 360
            ne, nn = e + step * math.sin(math.radians(course)), n + step * math.cos(math.radians(course))
        e, n = min(max(ne, x0), x1), min(max(nn, y0), y1)
    for _ in range(count - n_flight):
        pts.append((rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(0, 360), rng.uniform(*altitudes)))
    lon, lat = transformer(frame, "EPSG:4326").transform([p[0] for p in pts], [p[1] for p in pts])
    return [Waypoint(float(a), float(b), p[2], round(p[3], 1)) for a, b, p in zip(lon, lat, pts, strict=True)]


def ensure_views(area: str, source: Path, kind: str, count: int, seed: int = SEED) -> ViewSet:
    """Render (once) ``count`` views of ``kind`` (``main``: 80-150 m, ``low``: 40 m, ``repro``: the issue's)."""
    from wildnav.atomic import write_json_atomic
    from wildnav.results import read_truth
    from wildnav.simulate import TRUTH_NAME, simulate_flight

    if kind == "repro":
        params: dict[str, Any] = {"path": "random", "count": count, "altitude_m": 220.0, "photometric": "strong",
                                  "seed": 5}
    else:
        alts = ALTITUDE_RANGE if kind == "main" else (LOW_ALTITUDE, LOW_ALTITUDE)
        box = VIEW_BOX_M if kind == "main" else LOW_BOX_M
        params = {"camera": CAMERA, "width": WIDTH, "heading_noise_deg": HEADING_NOISE_DEG,
                  "heading_bias_deg": HEADING_BIAS_DEG, "tilt_noise_deg": TILT_DEG, "photometric": "strong",
                  "seed": seed}
    key = {"kind": kind, "count": count, "source": _source_id(source), **params, "v": 1}
    if kind != "repro":
        key.update(alts=alts, box=box, no_heading=NO_HEADING_SHARE)
    folder = OUT / "views" / area / f"{kind}-{count}-{_key(key)}"
    meta_path = folder / "views.json"
    if not meta_path.is_file():
        if kind == "repro":
            simulate_flight(source, folder, **params)
            flags = {f"DJI_{i + 1:04d}.JPG": False for i in range(count)}
        else:
            wps = _waypoints(source, count, alts, box, seed)
            simulate_flight(source, folder, waypoints=wps, altitude_m=alts[1], **params)
            rng = np.random.default_rng([seed, 99])
            chosen = set(rng.choice(count, size=round(NO_HEADING_SHARE * count), replace=False).tolist())
            flags = {f"DJI_{i + 1:04d}.JPG": i in chosen for i in range(count)}
        write_json_atomic(meta_path, {"params": key, "no_heading": flags})
    flags = json.loads(meta_path.read_text())["no_heading"]
    return ViewSet(folder, [folder / n for n in sorted(flags)], flags, read_truth(folder / TRUTH_NAME))


# ---------------------------------------------------------------------------------------------------------
# localizing and scoring
# ---------------------------------------------------------------------------------------------------------


@dataclass
class Row:
    """One (area, condition, extractor) of the table, with every photo's outcome."""

    area: str
    condition: str
    extractor: str
    map: str
    photos: list[dict[str, Any]] = field(default_factory=list)
    when: str = field(default_factory=lambda: time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
    load: float | None = None  # 1-minute load average when the row was done (the cores are shared)
    levels: dict[str, dict[str, Any]] = field(default_factory=dict)  # level -> build s/tile, MB/tile, load

    def _of(self, no_heading: bool | None) -> list[dict[str, Any]]:
        return [p for p in self.photos if no_heading is None or p["no_heading"] == no_heading]

    def summary(self, no_heading: bool | None = None) -> dict[str, Any]:
        """Counts and medians over the photos (``no_heading``: only those with / without heading)."""
        ps = self._of(no_heading)
        fixes = [p for p in ps if p["status"] == "fix" and p["error_m"] is not None]
        errs = [p["error_m"] for p in fixes]
        with_sigma = [p for p in fixes if p["sigma_m"]]
        return {
            "views": len(ps), "fixes": len(fixes),
            "within": {k: sum(e <= k for e in errs) for k in (10, 25, 50)},
            "wrong": sum(e > WRONG_M for e in errs),
            "median_err_m": statistics.median(errs) if errs else None,
            "sigma_n": len(with_sigma),
            "within_2sigma": sum(p["error_m"] <= 2 * p["sigma_m"] for p in with_sigma),
            "s_per_photo": statistics.median([p["time_s"] for p in ps]) if ps else None,
            "cpu_per_photo": statistics.median([p["cpu_s"] for p in ps]) if ps and all("cpu_s" in p for p in ps)
            else None,
            "misses": Counter(p["status"].removeprefix("no_fix:") for p in ps if p["status"] != "fix"),
        }


def make_localizer(map_dir: Path, extractor: str, options: Any, levels: list[str] | None = None, *,
                   runtime: str | None = None) -> Any:
    """The localizer under test, as ``wildnav run`` makes it (tile index, pyramid levels): ``options`` is a
    ``LocalizerConfig``, a dict of its fields, or None; ``levels``: only these of the levels the map holds
    (those ``tilegen build`` would write; a cached map may hold more from earlier runs); ``runtime``: where the
    photo's models run (None: ``options``' or torch)."""
    from wildnav.localize import LocalizerConfig, build_localizer

    conf = {"config": options} if isinstance(options, LocalizerConfig) else dict(options or {})
    if runtime is not None:
        conf["runtime"] = runtime
    return build_localizer(map_dir, extractor, levels=levels if levels is not None else True, **conf)[0]


def _sigma(res: Any, loc: Any) -> float | None:
    from wildnav.accuracy import result_sigma_m

    s = getattr(res, "sigma_m", None) or res.extra.get("sigma_m")
    if s is None and res.is_fix:
        s = result_sigma_m(res, loc.manifest.gsd_m)
    return float(s) if s is not None and math.isfinite(s) else None


def localize_photo(loc: Any, path: Path, truth: Any, *, no_heading: bool = False, no_meta: bool = False,
                   ) -> dict[str, Any]:
    """One photo through ``loc`` (metadata edited in memory as asked); its outcome, error and time."""
    from wildnav.photos import load_photo
    from wildnav.results import score

    t0, c0 = time.perf_counter(), time.process_time()
    image, meta = load_photo(path, min_long_side=loc.decode_long_side)
    if no_heading:
        meta = replace(meta, gimbal_yaw_deg=None, flight_yaw_deg=None, sensefly_heading_deg=None)
    if no_meta:
        meta = replace(meta, relative_altitude_m=None, absolute_altitude_m=None, gps_altitude_m=None,
                       sensefly_height_m=None, focal_length_mm=None, focal_35mm=None, focal_plane_px_per_mm=None)
    res = loc.localize(image, meta, filename=path.name)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    score(res, truth)
    sigma = _sigma(res, loc) if res.is_fix else None
    log.info("%s: %s err %s sigma %s %.2f s", path.name, res.status, metres(res.error_m), metres(sigma), elapsed)
    return {"name": path.name, "status": res.status, "latitude": res.latitude, "longitude": res.longitude,
            "error_m": res.error_m, "guess_error_m": res.guess_error_m,
            "sigma_m": sigma, "time_s": elapsed, "cpu_s": cpu, "no_heading": no_heading, "inliers": res.inliers,
            "tile": res.tile, "message": res.message, "level": res.extra.get("level"),
            "stage_s": res.extra.get("stage_s"), "verified_tiles": res.extra.get("verified_tiles"),
            "method": res.extra.get("method"), "retried": res.extra.get("retried_tiles"),
            "retry_s": res.extra.get("retry_s"), "retries": res.extra.get("retries")}


def superpoint_available() -> bool:
    from wildnav.features.weights import find_weights

    return find_weights("superpoint") is not None and find_weights("superpoint_lightglue") is not None


def areas_available() -> dict[str, Path]:
    return {p.stem: p for p in sorted((REAL / "areas").glob("*.tif"))}


def _plan(areas: list[str], conditions: list[str], extractors: list[str]) -> list[tuple[str, str, list[str]]]:
    plan = []
    for cond in conditions:
        exts = extractors if cond in MULTI_EXTRACTOR else extractors[:1]
        if cond == "cross":
            if (REAL / "cross-acquisition").is_dir():
                plan.append(("cross-acquisition", cond, exts))
            continue
        for area in areas:
            if cond != "repro" or area == REPRO_AREA:
                plan.append((area, cond, exts))
    return plan


def _map_for(area: str, cond: str, source: Path) -> MapSpec:
    if cond in ("native", "nometa"):
        return MapSpec(area, "native", source)
    if cond in ("fine", "fine-nometa"):
        return MapSpec(area, f"gsd{FINE_GSD}", source, FINE_GSD, VIEW_BOX_M)
    if cond == "low":
        return MapSpec(area, f"gsd{LOW_GSD}", source, LOW_GSD, LOW_BOX_M)
    if cond == "degraded":
        return MapSpec(area, f"degraded{DEGRADED_GSD}", degraded_raster(source), DEGRADED_GSD)
    if cond == "repro":  # a map for the 220 m flights
        return MapSpec(area, f"gsd{REPRO_GSD}", source, REPRO_GSD, altitude=(220.0, 220.0), camera=CAMERA)
    raise ValueError(cond)


def run_real(options: Any = None, *, areas: list[str] | None = None, conditions: list[str] | None = None,
             views: int = DEFAULT_VIEWS, repro_views: int = 20, extractors: list[str] | None = None,
             on_row: Any = None, runtime: str = "torch") -> list[Row]:
    """Localize every view of the chosen areas and conditions with ``options``; returns one Row per
    (area, condition, extractor). Maps and views are built on first use and cached. ``repro``: the issue's
    ``repro_views`` views (its case is 20). ``on_row(row)`` is called as each row completes. ``runtime``: where
    the photos' models run (``wildnav run --runtime``; the maps are built with torch either way)."""
    from wildnav.results import read_truth, truth_for

    found = areas_available()
    areas = list(found) if areas is None else areas
    unknown = [a for a in areas if a not in found]
    if unknown:
        raise ValueError(f"unknown area(s) {unknown}; choose from {sorted(found)}")
    conditions = list(CONDITIONS) if conditions is None else conditions
    extractors = list(extractors or default_extractors())
    rows: list[Row] = []
    locs: dict[tuple[str, str], Any] = {}

    def localizer(map_dir: Path, ext: str, info: dict[str, Any]) -> Any:
        key = (str(map_dir), ext)
        if key not in locs:
            locs.clear()  # one map's caches in memory at a time
            locs[key] = make_localizer(map_dir, ext, options, info.get("levels", {}).get(ext), runtime=runtime)
        return locs[key]

    for area, cond, exts in _plan(areas, conditions, extractors):
        if cond == "cross":
            cross = REAL / "cross-acquisition"
            truth = read_truth(cross / "truth.csv")
            photos = [cross / "uav_photo.jpg", cross / "uav_photo_with_focal.jpg"]
            for label, tif in (("dop", "map_dop.tif"), ("xdop", "map_xdop_other_acquisition.tif")):
                spec = MapSpec("cross-acquisition", label, cross / tif)
                info = ensure_map(spec, exts)
                for ext in exts:
                    loc = localizer(spec.folder, ext, info)
                    row = Row(f"cross:{label}", cond, ext, f"{label} {info['gsd_m']:.2f} m, {info['tiles']} tiles",
                              levels=level_costs(spec, info, ext))
                    for p in photos:
                        row.photos.append(localize_photo(loc, p, truth_for(p.name, truth)))
                    row.load = os.getloadavg()[0]
                    rows.append(row)
                    if on_row:
                        on_row(row)
            continue
        source = found[area]
        spec = _map_for(area, cond, source)
        info = ensure_map(spec, exts)
        kind = {"low": "low", "repro": "repro"}.get(cond, "main")
        vs = ensure_views(area, source, kind, repro_views if cond == "repro" else views)
        for ext in exts:
            loc = localizer(spec.folder, ext, info)
            row = Row(area, cond, ext, f"{info['gsd_m']:.2f} m, {info['tiles']} tiles",
                      levels=level_costs(spec, info, ext))
            for p in vs.photos:
                row.photos.append(localize_photo(loc, p, truth_for(p.name, vs.truth), no_heading=vs.no_heading[p.name],
                                                 no_meta=cond.endswith("nometa")))
            row.load = os.getloadavg()[0]
            rows.append(row)
            if on_row:
                on_row(row)
    return rows


def level_costs(spec: MapSpec, info: dict[str, Any], ext: str) -> dict[str, dict[str, Any]]:
    """Per level of ``ext`` on the map: build seconds per tile (and the load average then), cache MB per tile
    (the tile caches; the level's tile index, about 0.1-0.2 MB per tile, aside)."""
    out = {}
    tiles = max(1, int(info.get("tiles", 0)))
    for name in info.get("levels", {}).get(ext, [ext]):
        folder = spec.folder / "features" / name
        size = sum(p.stat().st_size for p in folder.glob("*.npz")) if folder.is_dir() else 0  # the tile caches
        secs = info.get("features_s", {}).get(name)
        out[name] = {"s_per_tile": None if secs is None else round(secs / tiles, 2), "mb_per_tile": round(
            size / tiles / 1e6, 2), "load": info.get("features_load", {}).get(name)}
    return out


def default_extractors() -> list[str]:
    return ["aliked", "disk", "sift"] + (["superpoint"] if superpoint_available() else [])


# ---------------------------------------------------------------------------------------------------------
# the table
# ---------------------------------------------------------------------------------------------------------


def _ratio(n: int, d: int) -> str:
    return f"{n}/{d} ({pct(n, d)})" if d else "-"


def _secs(summary: dict[str, Any]) -> str:
    """Median wall s/photo, and CPU s/photo (all threads) in brackets where recorded: the CPU time barely
    moves with the load of a shared machine, the wall time does."""
    wall, cpu = summary["s_per_photo"], summary.get("cpu_per_photo")
    return metres(wall, 2) + ("" if cpu is None else f" (cpu {cpu:.2f})")


def format_table(rows: list[Row]) -> str:
    out = ["| area | condition | extractor | map | views | fixes | fix rate | <=10 m | <=25 m | <=50 m "
           "| wrong (>50 m) | median err m | within 2 sigma | s/photo | no heading: views, fixes, <=25 m, s/photo "
           "| misses | measured |",
           "|---" * 17 + "|"]
    for r in rows:
        s, nh = r.summary(), r.summary(no_heading=True)
        v = s["views"]
        nh_txt = (f"{nh['views']}, {nh['fixes']}, {nh['within'][25]}, {_secs(nh)}" if nh["views"] else "-")
        misses = ", ".join(f"{k} {n}" for k, n in s["misses"].most_common()) or "-"
        out.append(f"| {r.area} | {r.condition} | {r.extractor} | {r.map} | {v} | {s['fixes']} | "
                   f"{pct(s['fixes'], v)} | {pct(s['within'][10], v)} | {pct(s['within'][25], v)} | "
                   f"{pct(s['within'][50], v)} | {s['wrong']} | "
                   f"{metres(s['median_err_m'])} | {_ratio(s['within_2sigma'], s['sigma_n'])} | "
                   f"{_secs(s)} | {nh_txt} | {misses} | {r.when}"
                   f"{'' if r.load is None else f', load {r.load:.1f}'} |")
    costs = [r for r in rows if r.levels]
    if costs:
        out += ["", "Cache levels of each map (those `tilegen build --features` writes for it: "
                "wildnav.features.pyramid; build s/tile measured when the level was added, load average then) and "
                "the levels the photos used:", "",
                "| area | condition | map | level | build s/tile | tile caches MB/tile | photos matched on it |",
                "|---" * 7 + "|"]
        seen = set()
        for r in costs:
            used = Counter(p.get("level") for p in r.photos)
            for name, c in r.levels.items():
                key = (r.area, r.condition, name)
                if key in seen:
                    continue
                seen.add(key)
                secs = "-" if c["s_per_tile"] is None else f"{c['s_per_tile']:.1f}" + (
                    f" (load {c['load']:.1f})" if c.get("load") is not None else "")
                out.append(f"| {r.area} | {r.condition} | {r.map} | {name} | {secs} | {c['mb_per_tile']:.2f} | "
                           f"{used.get(name, 0)} |")
    cross = [r for r in rows if r.condition == "cross"]
    if cross:
        out += ["", "Cross-acquisition photo, per photo (error = fix to the camera's nadir from truth.csv):", "",
                "| map | extractor | photo | status | error m | 1-sigma m | inside 2 sigma |", "|---" * 7 + "|"]
        for r in cross:
            for p in r.photos:
                inside = ("-" if p["status"] != "fix" else
                          "no sigma" if not p["sigma_m"] else "yes" if p["error_m"] <= 2 * p["sigma_m"] else "**no**")
                out.append(f"| {r.area} | {r.extractor} | {p['name']} | {p['status']} | {metres(p['error_m'])} | "
                           f"{metres(p['sigma_m'], 2)} | {inside} |")
    return "\n".join(out)


EXPLAIN = (
    'See the docstring of bench/bench_real.py for how the maps, views and conditions are made. Fix rate '
    'and the <=N m shares are of all views; wrong = fixes more than 50 m off; within 2 sigma = share of '
    'fixes whose error is at most twice the reported 1-sigma; s/photo = median wall time per photo '
    '(decode included), and in brackets the median CPU time of the process (all threads; it barely moves '
    'with the load of a shared machine, the wall time does). 30 % of the views carry no heading (broken '
    'out). Misses: no_fix reasons. Seasonal change and sun-cast shadows are not simulated yet '
    '(wildnav.simulate has cloud shadows only).'
)


def note(args: argparse.Namespace, seconds: float, load_start: float) -> str:
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    if args.table_only:
        opts = args.options or "default"
        return (f"Rows measured by earlier runs of `.venv/bin/python -m bench real` (options {opts}, "
                f"{args.views} views per condition, repro {args.repro_views}; {args.threads} CPU threads; each row's "
                f"date (and load average, on {os.cpu_count()} cores, when recorded) in \"measured\"), tabled with "
                f"`--table-only` on {when}. The cores are shared: s/photo is inflated by the load. {EXPLAIN}")
    cmd = " ".join([".venv/bin/python -m bench real --", *sys.argv[1:]]) if sys.argv[1:] else \
        ".venv/bin/python -m bench real"
    return (f"`{cmd}` ({args.threads} CPU threads; load average {load_start:.1f} at the start, {load_note()} at the "
            f"end (the cores are shared: s/photo is inflated by the load); {when}; {seconds:.0f} s in all, map builds "
            f"included when not cached). Rows of earlier runs with the same options and view counts are merged in "
            f"(their date in \"measured\"). {EXPLAIN}")


ORDER = {c: i for i, c in enumerate(CONDITIONS)}


def _rows_dir(options: Any, views: int, repro_views: int, runtime: str = "torch") -> Path:
    """Where each row of a run is saved: one folder per (localizer options, view counts, cache precision of each
    extractor: rows of caches at another precision are never merged); the cross rows (two photos whatever the
    view counts) in the folder of view counts 0."""
    from wildnav.features.registry import CONFS

    opts = asdict(options) if hasattr(options, "__dataclass_fields__") else dict(options or {})
    precision = {name: CONFS[name]["descriptor_dtype"] for name in ("aliked", "disk", "sift", "superpoint")}
    key = {"options": opts, "views": views, "repro_views": repro_views, "level_rule": 1, "precision": precision}
    if runtime != "torch":  # the rows of torch runs keep their folder
        key["runtime"] = runtime
    return OUT / "rows" / _key(key)


def save_row(folder: Path, cross_folder: Path, row: Row) -> None:
    from wildnav.atomic import write_json_atomic

    where = cross_folder if row.condition == "cross" else folder
    write_json_atomic(where / f"{row.area}__{row.condition}__{row.extractor}.json", asdict(row))


def load_rows(*folders: Path) -> list[Row]:
    rows = []
    for p in sorted(q for f in folders for q in f.glob("*.json")):
        try:
            rows.append(Row(**json.loads(p.read_text())))
        except (OSError, ValueError, TypeError):
            log.warning("ignoring unreadable row %s", p)
    return rows


def sort_rows(rows: list[Row]) -> list[Row]:
    ext_order = {e: i for i, e in enumerate(EXTRACTORS)}
    return sorted(rows, key=lambda r: (r.condition == "cross", r.area, ORDER.get(r.condition, 99),
                                       ext_order.get(r.extractor, 99)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help=f"one area ({REPRO_AREA}), 8 views per condition")
    ap.add_argument("--areas", default="", help="comma list of areas (default: all in ../shared/data/real/areas)")
    ap.add_argument("--conditions", default=",".join(CONDITIONS), help="comma list of " + ", ".join(CONDITIONS))
    ap.add_argument("--views", type=int, default=DEFAULT_VIEWS, help="views per area and condition")
    ap.add_argument("--repro-views", type=int, default=20, help="views of the repro condition (the issue's: 20)")
    ap.add_argument("--extractors", default="",
                    help="comma list (default: aliked,disk,sift, +superpoint when its weights exist); the first runs "
                         f"every condition, all run {', '.join(MULTI_EXTRACTOR)}")
    ap.add_argument("--options", default="", help='localizer options as JSON, e.g. \'{"max_work_pixels": 0}\'')
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runtime", default="torch", choices=("torch", "onnx", "openvino"),
                    help="where the photos' models run (`wildnav run --runtime`; the maps are built with torch)")
    ap.add_argument("--no-merge", dest="merge", action="store_false",
                    help="table of this run's rows only (default: also rows measured earlier with the same options "
                         "and view counts, each with its date)")
    ap.add_argument("--no-record", action="store_true", help="do not update bench/RESULTS.md")
    ap.add_argument("--table-only", action="store_true",
                    help="localize nothing: print (and record) the table of the rows saved by earlier runs with the "
                         "same options and view counts")
    ap.add_argument("--remark", default="", help="a sentence added to the note recorded in bench/RESULTS.md")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    log.setLevel(logging.INFO)
    if not (REAL / "areas").is_dir():
        print(f"bench real: skipped, no real data at {REAL}")
        return 0
    from wildnav.features import configure_threads

    configure_threads(args.threads)
    conditions = [c.strip() for c in args.conditions.split(",") if c.strip()]
    bad = [c for c in conditions if c not in CONDITIONS]
    if bad:
        ap.error(f"unknown condition(s) {bad}; choose from {', '.join(CONDITIONS)}")
    areas = [a.strip() for a in args.areas.split(",") if a.strip()] or None
    if args.quick:
        areas, args.views, args.repro_views = areas or [REPRO_AREA], min(args.views, 8), min(args.repro_views, 8)
    extractors = [e.strip() for e in args.extractors.split(",") if e.strip()] or default_extractors()
    bad = [e for e in extractors if e not in EXTRACTORS]
    if bad:
        ap.error(f"unknown extractor(s) {bad}; choose from {', '.join(EXTRACTORS)}")
    if "superpoint" in extractors and not superpoint_available():
        ap.error("superpoint: its weights are absent (see wildnav/features/weights.py)")
    try:
        options = json.loads(args.options) if args.options else None
        from wildnav.localize import LocalizerConfig

        LocalizerConfig.from_kwargs(**dict(options or {}))
    except (ValueError, TypeError) as exc:
        print(f"error: --options: {exc}", file=sys.stderr)
        return 2
    t0, load0 = time.perf_counter(), os.getloadavg()[0]
    rows_dir = _rows_dir(options, args.views, args.repro_views, args.runtime)
    cross_dir = _rows_dir(options, 0, 0, args.runtime)
    done: list[Row] = []

    def table() -> str:
        keys = {(r.area, r.condition, r.extractor) for r in done}
        earlier = [r for r in load_rows(rows_dir, cross_dir) if (r.area, r.condition, r.extractor) not in keys]
        return format_table(sort_rows(done + (earlier if args.merge else [])))

    def on_row(row: Row) -> None:
        done.append(row)
        save_row(rows_dir, cross_dir, row)
        print(format_table([row]).splitlines()[2], flush=True)
        if not args.no_record:
            record("real", f"{note(args, time.perf_counter() - t0, load0)} {args.remark}\n\n{table()}")

    if args.table_only:
        text = format_table(sort_rows(load_rows(rows_dir, cross_dir)))
        print(text)
        if not args.no_record:
            record("real", f"{note(args, 0.0, load0)} {args.remark}\n\n{text}")
        return 0
    try:
        run_real(options, areas=areas, conditions=conditions, views=args.views, repro_views=args.repro_views,
                 extractors=extractors, on_row=on_row, runtime=args.runtime)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    text = table()
    print(text)
    if not args.no_record:
        record("real", f"{note(args, time.perf_counter() - t0, load0)} {args.remark}\n\n{text}")
    print(f"\n(total {time.perf_counter() - t0:.0f} s; per-photo results in {rows_dir.relative_to(ROOT)}/)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
