"""Speed at scale and tracking (issue 6): cold start, prior/tracking, index recall, growth, memory, sigma.

Run: ``.venv/bin/python bench/bench_scale.py [--photos N] [--views N] [--threads 2] [--grid 40x25]``. It prints a
table and writes it into bench/RESULTS.md, section "scale". Maps and rendered photos are cached in bench/out/scale/;
``--build-only`` builds (or resumes) them and stops (hours on 2 shared cores: ~10 s per tile under load).

Maps (every tile built by ``tilegen.build.build_map`` into 1400x1200 tiles, 25 % overlap, with its real ALIKED cache
of the default ``aliked`` configuration, no pyramid level: the bench measures the base configuration only):

* ``map40``: a synthetic world (seed 11, 0.15 m/px, EPSG:3067, tiled in UTM), 54 tiles.
* ``area_*``: every real satellite mosaic in ``../shared/data/real/areas/`` (four places, EPSG:3857) built at
  0.15 m/px (UTM), 178 tiles in all. Set ``WILDNAV_SHARED_DATA`` to the data folder when it is not next to the
  checkout; without it the bench uses generator worlds only.
* ``world<seed>``: generator worlds of other seeds (12 x 8 tiles each, tiled in their own CRS, the last one
  smaller), as many as it takes to fill the grid: 8 worlds with the real areas, 10 without them.
* ``map1000``: 1,000 tiles on a 40 x 25 grid (``--grid``; another grid gives ``map<N>``) with the same tile
  spacing. The true ``map40`` tiles sit in the middle at their real positions; the other 946 cells hold the
  distractor tiles, each once (a fixed shuffle of the ``area_*`` and ``world<seed>`` tiles, under new tile ids and
  footprints). Tile files and base caches are hard links of the source maps' files, one link per source file
  (no copy, no repeat): the bench checks that the tile files and the caches have as many distinct sha256 as the
  grid has cells, and prints them.

Everything is cached under ``bench/out/scale/`` and reused by later runs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import os
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rasterio
from affine import Affine
from rasterio.windows import Window

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's wildnav/tilegen, not an installed one
from wildnav.mapformat import MapFolder, MapManifest, TileRecord, tile_id

log = logging.getLogger("bench.scale")

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out" / "scale"
REAL_AREAS = Path(os.environ.get("WILDNAV_SHARED_DATA", ROOT.parent / "shared" / "data")) / "real" / "areas"
GSD = 0.15
COLS, ROWS = 8, 5  # the real map's grid (the build adds a partly covered column and row: 9 x 6 tiles)
WORLD_PX = (1400 + (COLS - 1) * 1050, 1200 + (ROWS - 1) * 900)
BIG_COLS, BIG_ROWS = 40, 25
CONF = "aliked"
# distractor worlds: DISTRACTOR_GRID tiles each (a world of cols*1050 x rows*900 px gives that grid), one seed each
DISTRACTOR_SEEDS = (23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71)
DISTRACTOR_GRID = (12, 8)


def build_real_map(name: str, seed: int, size_px: tuple[int, int] = WORLD_PX, *, distractor: bool = False) -> MapFolder:
    """A world raster and its tilegen map with the base ALIKED cache (cached).

    A ``distractor`` world has no overviews and is tiled in its own CRS at GSD (no reprojection: a world of
    cols*1050 x rows*900 px then gives exactly cols x rows tiles, none of them a sliver).
    """
    from wildnav.world import generate_world

    OUT.mkdir(parents=True, exist_ok=True)
    world = OUT / f"world_{name}.tif"
    if not world.is_file():
        t0 = time.perf_counter()
        generate_world(world, size_px=size_px, gsd_m=GSD, seed=seed, overviews=not distractor)
        log.info("world %s: %.0f s", world.name, time.perf_counter() - t0)
    if not distractor:
        return _build(name, world)
    return _build(name, world, gsd=GSD, crs=_world_frame(world)[1], bare=True)


def _build(name: str, source: Path, gsd: float | None = None, crs: str | None = None, *,
           bare: bool = False) -> MapFolder:
    """``tilegen.build.build_map`` of ``source`` into bench/out/scale/NAME with the base ALIKED cache (resumed).

    No pyramid level: the build is asked for ``levels=["aliked"]`` (it writes its default levels for the
    flights otherwise); ``bare``: the tiles are built without features and the base cache is added after, as
    ``tilegen features`` does for one configuration (how the distractor maps were started).
    """
    from tilegen.build import build_map
    from wildnav.features import get_extractor
    from wildnav.features.mapjob import compute_map_features

    folder = MapFolder(OUT / name)
    t0 = time.perf_counter()  # a re-run resumes: only tiles or caches missing or made with another conf are redone
    report = build_map([str(source)], folder.root, gsd=gsd, crs=crs, features="none" if bare else CONF,
                       levels=[CONF], workers=1, progress=True, resume=True)
    if not report.complete:
        raise RuntimeError(f"map {name} is incomplete: {report.missing[:5]}")
    if bare:
        compute_map_features(folder, folder.load(), get_extractor(CONF), progress=True)
    log.info("map %s: %d tiles written in %.0f s", name, report.tiles_written, time.perf_counter() - t0)
    return folder


def build_area_maps() -> list[MapFolder]:
    """Every real satellite mosaic in ../shared/data/real/areas built at GSD (none when the folder is absent)."""
    return [_build(f"area_{p.stem}", p, gsd=GSD, bare=True) for p in sorted(REAL_AREAS.glob("*.tif"))]


def distractor_worlds(n_tiles: int) -> list[tuple[int, tuple[int, int]]]:
    """(seed, (cols, rows)) of the generator worlds that give at least ``n_tiles`` tiles (the last one smaller)."""
    cols, rows = DISTRACTOR_GRID
    out = []
    for seed in DISTRACTOR_SEEDS:
        if n_tiles <= 0:
            break
        c = min(cols, math.ceil(n_tiles / rows))
        out.append((seed, (c, rows)))
        n_tiles -= c * rows
    if n_tiles > 0:
        raise ValueError(f"DISTRACTOR_SEEDS too short for {n_tiles} more tiles")
    return out


def build_distractor_maps(n_tiles: int) -> list[MapFolder]:
    """Maps of generator worlds (distinct seeds) holding at least ``n_tiles`` tiles."""
    return [build_real_map(f"world{seed}", seed, (c * 1050, r * 900), distractor=True)
            for seed, (c, r) in distractor_worlds(n_tiles)]


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        dst.unlink()
    os.link(src, dst)


def assemble_big_map(real: MapFolder, distractors: list[MapFolder], name: str = "map1000",
                     grid: tuple[int, int] = (BIG_COLS, BIG_ROWS)) -> MapFolder:
    """The 1,000-tile map: ``real`` in the middle of a grid filled with the distinct tiles of ``distractors``.

    Each source tile and its base cache are hard-linked once (a link, not a copy); a tile never appears twice.
    """
    folder = MapFolder(OUT / name)  # re-linked on every run (cheap), so it always holds the current caches
    rm = real.load()
    by_rc = {(t.row, t.col): t for t in rm.tiles}
    rows, cols = max(t.row for t in rm.tiles) + 1, max(t.col for t in rm.tiles) + 1
    t00 = by_rc[(0, 0)]
    step_x = by_rc[(0, 1)].transform[2] - t00.transform[2]
    step_y = by_rc[(1, 0)].transform[5] - t00.transform[5]
    big_cols, big_rows = grid
    r0, c0 = (big_rows - rows) // 2, (big_cols - cols) // 2
    pool = [(f, t) for f in distractors for t in f.load().tiles]
    need = big_rows * big_cols - len(rm.tiles)
    if len(pool) < need:
        raise ValueError(f"{len(pool)} distractor tiles, {need} needed")
    # a fixed shuffle spreads real imagery and generator worlds over the grid
    order = np.random.default_rng(0).permutation(len(pool))[:need]
    pool = [pool[i] for i in order]
    if folder.root.exists():
        for sub in (folder.tiles_dir, folder.features_dir(CONF)):
            for p in (sub.glob("*") if sub.is_dir() else ()):
                p.unlink()
    tiles: list[TileRecord] = []
    used: dict[str, int] = {f.root.name: 0 for f in distractors}  # cells each distractor map fills
    k = 0
    for r in range(big_rows):
        for c in range(big_cols):
            tid = tile_id(r, c)
            real_tile = by_rc.get((r - r0, c - c0))
            if real_tile is not None:
                src_folder, src = real, real_tile
            else:
                src_folder, src = pool[k]
                used[src_folder.root.name] += 1
                k += 1
            a = Affine(*src.transform)
            tr = Affine(a.a, a.b, t00.transform[2] + (c - c0) * step_x, a.d, a.e, t00.transform[5] + (r - r0) * step_y)
            rec = replace(src, id=tid, file=f"tiles/{tid}.tif", row=r, col=c, transform=tuple(tr)[:6],
                          corners=TileRecord.corners_for(tr, rm.crs, src.width, src.height),
                          keypoints={CONF: src.keypoints[CONF]})
            _link(src_folder.tile_path(src), folder.tile_path(rec))
            _link(src_folder.cache_path(CONF, src.id), folder.cache_path(CONF, tid))
            tiles.append(rec)
    manifest = MapManifest(
        name=name, crs=rm.crs, gsd_m=rm.gsd_m, tile_width=rm.tile_width, tile_height=rm.tile_height,
        overlap=rm.overlap, bbox=rm.bbox, sources=rm.sources, settings={**rm.settings, "bench": "assembled"},
        settings_hash=rm.settings_hash, tool_version=rm.tool_version, created=rm.created, updated=rm.updated,
        complete=True, grid={"rows": big_rows, "cols": big_cols, "real_offset": [r0, c0], "distractors": used},
        features={CONF: rm.features[CONF]}, tiles=tiles,
    )
    folder.save(manifest)
    return folder


def distinct_files(folder: MapFolder) -> dict[str, int]:
    """How many tiles, and distinct tile files and base caches (by sha256 of their bytes), ``folder`` holds."""
    tiles = folder.load().tiles

    def digests(paths: list[Path]) -> set[str]:
        return {hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}

    return {"tiles": len(tiles), "tile_files": len(digests([folder.tile_path(t) for t in tiles])),
            "caches": len(digests([folder.cache_path(CONF, t.id) for t in tiles]))}


def build_all(grid: tuple[int, int] = (BIG_COLS, BIG_ROWS)) -> tuple[MapFolder, MapFolder, dict[str, Any]]:
    """map40, the distractor maps (real areas first, then generator worlds), the assembled big map (map1000 on
    the default grid), and how many tiles each distractor map gave and how many distinct tile files and caches
    the big map holds."""
    n_big = grid[0] * grid[1]
    real = build_real_map("map40", seed=11)
    n_real = len(real.load().tiles)
    areas = build_area_maps()
    n_areas = sum(len(a.load().tiles) for a in areas)
    worlds = build_distractor_maps(n_big - n_real - n_areas)
    big = assemble_big_map(real, areas + worlds, f"map{n_big}", grid)
    counts = distinct_files(big)
    print(f"{big.root.name}: {counts['tiles']} tiles, {counts['tile_files']} distinct tile files, {counts['caches']} "
          "distinct caches (sha256)", flush=True)
    if not counts["tiles"] == counts["tile_files"] == counts["caches"] == n_big:
        raise RuntimeError(f"{big.root.name} repeats tiles or caches: {counts}")
    used = big.load().grid["distractors"]  # the last world may give spare tiles
    info = {"distractor_areas": {f.root.name.removeprefix("area_"): used[f.root.name] for f in areas},
            "distractor_worlds": {int(f.root.name.removeprefix("world")): used[f.root.name] for f in worlds},
            "distinct_tile_files": counts["tile_files"], "distinct_caches": counts["caches"],
            "grid": f"{grid[0]}x{grid[1]}"}
    return real, big, info


# ---------------------------------------------------------------------------------------------------------
# Photos: rendered from the real map's world raster with a known pose (pinhole camera over flat ground)
# ---------------------------------------------------------------------------------------------------------
CAMERA = "h20t-small"  # 1024 x 768, 82.9 deg diagonal FOV (the paper's H20T wide camera, downsized)
ALTITUDE = 120.0
INTERVAL_S = 2.0
SPEED = 12.0


def _world_frame(world: Path) -> tuple[Affine, str, tuple[int, int]]:
    with rasterio.open(world) as src:
        return src.transform, src.crs.to_string(), (src.width, src.height)


def render_photo(world: Path, pose: Any, rng: np.random.Generator) -> np.ndarray:
    """The view of ``world`` from ``pose`` (east/north in the world's CRS metres), with photometric change."""
    from wildnav.camera import camera_preset, footprint, homography_ground_to_image

    cam = camera_preset(CAMERA)
    tr, _, (ww, wh) = _world_frame(world)
    fp = footprint(cam, pose)
    cols, rows = ~tr * (fp[:, 0], fp[:, 1])
    x0, y0 = max(0, int(np.floor(np.min(cols))) - 4), max(0, int(np.floor(np.min(rows))) - 4)
    x1, y1 = min(ww, int(np.ceil(np.max(cols))) + 4), min(wh, int(np.ceil(np.max(rows))) + 4)
    with rasterio.open(world) as src:
        win = np.moveaxis(src.read([1, 2, 3], window=Window(x0, y0, x1 - x0, y1 - y0)), 0, -1)
    a = tr * Affine.translation(x0, y0)
    ground_from_px = np.array([[a.a, a.b, a.c], [a.d, a.e, a.f], [0, 0, 1.0]])
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])  # corner-origin pixel frames -> OpenCV's centre indices
    h = np.linalg.inv(half) @ homography_ground_to_image(cam, pose) @ ground_from_px @ half
    img = cv2.warpPerspective(np.ascontiguousarray(win), h, (cam.width, cam.height), flags=cv2.INTER_AREA,
                              borderMode=cv2.BORDER_REFLECT)
    # photometric change: gain, gamma, a colour cast, blur and sensor noise
    f = img.astype(np.float32) / 255.0
    f = np.clip(f * rng.uniform(0.85, 1.15) * rng.uniform(0.95, 1.05, 3), 0, 1) ** rng.uniform(0.85, 1.15)
    f = cv2.GaussianBlur(f, (0, 0), 0.6)
    f = f + rng.normal(0, 0.012, f.shape).astype(np.float32)
    return (np.clip(f, 0, 1) * 255).astype(np.uint8)


def metadata_for(name: str, pose: Any, t: float) -> Any:
    from datetime import datetime, timedelta, timezone

    from wildnav.camera import FULL_FRAME_DIAGONAL_MM, camera_preset
    from wildnav.metadata import PhotoMetadata

    cam = camera_preset(CAMERA)
    f35 = cam.fx / math.hypot(cam.width, cam.height) * FULL_FRAME_DIAGONAL_MM
    return PhotoMetadata(path=name, width=cam.width, height=cam.height, focal_35mm=f35,
                         gimbal_yaw_deg=pose.heading_deg, gimbal_pitch_deg=pose.pitch_deg,
                         gimbal_roll_deg=pose.roll_deg, relative_altitude_m=pose.altitude_m,
                         datetime_original=datetime(2026, 6, 1, 10, 0, tzinfo=timezone.utc) + timedelta(seconds=t))


def real_area(real: MapFolder, world_crs: str) -> tuple[float, float, float, float]:
    """(left, bottom, right, top) in the world raster's CRS of the area inside all of the real map's tiles."""
    from wildnav.geo import from_lonlat

    lat = np.array([c[0] for t in real.load().tiles for c in t.corners.values()])
    lon = np.array([c[1] for t in real.load().tiles for c in t.corners.values()])
    x, y = from_lonlat(world_crs, lon, lat)
    return float(np.min(x)) + 20, float(np.min(y)) + 20, float(np.max(x)) - 20, float(np.max(y)) - 20


def make_poses(real: MapFolder, world_crs: str, n_flight: int, n_views: int, seed: int = 7) -> tuple[list, list]:
    """A flight (a curved line at SPEED, one photo every INTERVAL_S) and random single views, inside the map."""
    from wildnav.camera import CameraPose

    rng = np.random.default_rng(seed)
    left, bottom, right, top = real_area(real, world_crs)
    m = 110.0  # keep the footprint inside the map
    flight = []
    e, n = left + m + 40.0, bottom + (top - bottom) * 0.35
    course = 70.0
    for i in range(n_flight):
        course += rng.normal(0, 3.0)
        heading = (course + rng.normal(0, 4.0)) % 360.0
        flight.append((i * INTERVAL_S, CameraPose(e, n, ALTITUDE + rng.normal(0, 2), heading,
                                                   -90.0 + rng.normal(0, 2.0), rng.normal(0, 1.5))))
        e += SPEED * INTERVAL_S * math.sin(math.radians(course))
        n += SPEED * INTERVAL_S * math.cos(math.radians(course))
        if not (left + m < e < right - m and bottom + m < n < top - m):
            course += 180.0
    views = [
        CameraPose(rng.uniform(left + m, right - m), rng.uniform(bottom + m, top - m), ALTITUDE + rng.normal(0, 5),
                   rng.uniform(0, 360), -90.0 + rng.normal(0, 3.0), rng.normal(0, 2.0))
        for _ in range(n_views)
    ]
    return flight, views


# ---------------------------------------------------------------------------------------------------------
# Measurements
# ---------------------------------------------------------------------------------------------------------
def _lonlat(crs: str, e: float, n: float) -> tuple[float, float]:
    from wildnav.geo import to_lonlat

    lon, lat = to_lonlat(crs, e, n)
    return float(lon), float(lat)


def _tiles_containing(manifest: MapManifest, lon: float, lat: float) -> set[str]:
    from wildnav.localize import Prior
    from wildnav.prior import tiles_in_disc

    return set(tiles_in_disc(manifest, Prior(lat, lon, 0.01)))


class CachedExtraction:
    """Extract each (photo, view) once and share it between the configurations measured."""

    def __init__(self) -> None:
        self.memo: dict[tuple, Any] = {}
        self.seconds: dict[str, float] = {}
        self.current = ""

    def wrap(self, loc: Any) -> None:
        original = loc.extract_view

        def extract_view(view: Any) -> Any:
            key = (self.current, round(view.rotation_deg, 3), round(view.scale, 5), view.image.shape)
            if key not in self.memo:
                t0 = time.perf_counter()
                self.memo[key] = original(view)
                self.seconds[self.current] = self.seconds.get(self.current, 0.0) + time.perf_counter() - t0
            view.features = self.memo[key]
            return view.features

        loc.extract_view = extract_view


def make_localizer(folder: MapFolder, *, index: bool, lazy: bool) -> tuple[Any, Any]:
    """A Localizer on ``folder`` as the factory builds it (:mod:`wildnav.localize.factory`): with ``index`` its
    ranker shortlists through the map's tile index (built first when missing), as ``wildnav run --index`` does;
    without, it ranks exhaustively (the caches read lazily with ``lazy``). Returns it and its ranker (None
    without an index)."""
    from wildnav.features import get_extractor
    from wildnav.features.tilestore import LazyTileFeatures
    from wildnav.localize.factory import level_localizer, single_localizer

    ext = get_extractor(CONF)
    manifest = folder.load()
    if index:
        loc, _ = level_localizer(folder, manifest, ext, True, {})
        return loc, loc.ranker
    feats = LazyTileFeatures(folder, manifest, ext) if lazy else None
    return single_localizer(folder.root, ext, tile_features=feats), None


def run_config(loc: Any, photos: list, cache: CachedExtraction, *, prior_mode: bool = False) -> list[dict[str, Any]]:
    """Localize ``photos`` (name, image, meta, truth (lon, lat), t); prior_mode: FlightTracker prior + gate."""
    from wildnav.accuracy import result_sigma_m
    from wildnav.geo import distance_m
    from wildnav.prior import tiles_in_disc
    from wildnav.tracking import FlightTracker

    tracker = FlightTracker(loc.manifest.gsd_m, max_speed_mps=25.0)
    rows = []
    for name, image, meta, truth, t in photos:
        cache.current = name
        prior = None
        searched = len(loc.tiles)
        if prior_mode:
            disc = tracker.prior_for(t)
            if disc is not None:
                prior = replace(disc, predicted=tracker.prediction(t))
                searched = len(tiles_in_disc(loc.manifest, disc))
        before = cache.seconds.get(name, 0.0)
        t0 = time.perf_counter()
        res = loc.localize(image, meta, prior, filename=name)
        raw_status = res.status
        sigma = result_sigma_m(res, loc.manifest.gsd_m)
        if prior_mode:
            tracker.process(res, t)
        wall = time.perf_counter() - t0
        extract_s = cache.seconds.get(name, 0.0)
        fresh = cache.seconds.get(name, 0.0) - before  # extraction done in this call (0 when shared)
        guess = (res.guess_longitude, res.guess_latitude)
        err = distance_m(guess[0], guess[1], *truth) if guess[0] is not None else float("nan")
        log.info("%s: %s err %.1f m, %.1f s (searched %d)", name, res.status, err, wall - fresh + extract_s, searched)
        rows.append({"name": name, "status": res.status, "raw_status": raw_status, "err": err, "sigma": sigma,
                     "t": t, "lat": res.guess_latitude, "lon": res.guess_longitude, "tile": res.tile,
                     "time_s": wall - fresh + extract_s, "match_s": wall - fresh, "extract_s": extract_s,
                     "searched": searched, "confidence": res.confidence})
    return rows


def track_filter(rows: list[dict[str, Any]]) -> list[bool]:
    """Gate each fix of a flight through a Track; True where the track accepts (non-fixes: False)."""
    from wildnav.tracking import Track

    track = Track(max_speed_mps=25.0)
    out = []
    for r in rows:
        if r["status"] != "fix":
            out.append(False)
            continue
        out.append(track.update(r["lat"], r["lon"], r["t"], r["sigma"]).accepted)
    return out


def peak_rss_mb() -> float:
    """This process's peak RSS: VmHWM (Linux; ru_maxrss would carry over the parent's peak across fork+exec)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _median(xs: list[float]) -> float:
    xs = [x for x in xs if x == x]
    return statistics.median(xs) if xs else float("nan")


def memory_probe(map_dir: Path) -> None:
    """Child process: flight-time RSS of the 1,000-tile map with the index, one photo localized (JSON)."""
    import psutil

    loc, _ = make_localizer(MapFolder(map_dir), index=True, lazy=True)
    rss_loaded = psutil.Process().memory_info().rss / 2**20
    world = OUT / "world_map40.tif"
    crs = _world_frame(world)[1]
    flight, _ = make_poses(MapFolder(OUT / "map40"), crs, 1, 0)
    t, pose = flight[0]
    image = render_photo(world, pose, np.random.default_rng(99))
    res = loc.localize(image, metadata_for("probe.jpg", pose, t), None, filename="probe.jpg")
    print(json.dumps({"rss_loaded_mb": rss_loaded, "rss_mb": psutil.Process().memory_info().rss / 2**20,
                      "peak_rss_mb": peak_rss_mb(), "status": res.status}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", type=int, default=10, help="photos in the benchmark flight")
    ap.add_argument("--cold-photos", type=int, default=3, help="flight photos used for the cold-start timings")
    ap.add_argument("--views", type=int, default=6, help="extra random views for the index recall")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-record", action="store_true", help="do not update bench/RESULTS.md")
    ap.add_argument("--grid", default=f"{BIG_COLS}x{BIG_ROWS}",
                    help="COLSxROWS of the big map (every cell a different tile; default: 1,000 tiles)")
    ap.add_argument("--build-only", action="store_true", help="build (or resume) the maps, then stop")
    ap.add_argument("--memory-probe", metavar="MAP", help=argparse.SUPPRESS)
    ap.add_argument("--memory-only", action="store_true",
                    help="re-measure only the memory of the last run (bench/out/scale/scale_results.json)")
    args = ap.parse_args()
    os.environ["WILDNAV_NUM_THREADS"] = str(args.threads)
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    log.setLevel(logging.INFO)
    from wildnav.features import configure_threads
    from wildnav.index import set_threads

    configure_threads(args.threads)
    set_threads(args.threads)
    if args.memory_probe:
        memory_probe(Path(args.memory_probe))
        return
    if args.memory_only:
        saved = json.loads((OUT / "scale_results.json").read_text())
        table = saved["table"]
        table.update({f"mem_{k}": v for k, v in measure_memory(OUT / "map1000", args.threads).items()})
        (OUT / "scale_results.json").write_text(json.dumps({**saved, "table": table}, indent=1, default=str))
        finish(table, args.no_record)
        return
    cols, rows = (int(v) for v in args.grid.lower().split("x"))
    real, big, info = build_all((cols, rows))
    if args.build_only:
        return
    world = OUT / "world_map40.tif"
    crs = _world_frame(world)[1]  # poses are in the world raster's CRS (the map may use another)
    flight, views = make_poses(real, crs, args.photos, args.views)
    rng = np.random.default_rng(99)
    photos = []
    for i, (t, pose) in enumerate(flight):
        name = f"flight_{i:03d}.jpg"
        photos.append((name, render_photo(world, pose, rng), metadata_for(name, pose, t),
                       _lonlat(crs, pose.east, pose.north), t))
    view_photos = []
    for i, pose in enumerate(views):
        name = f"view_{i:03d}.jpg"
        view_photos.append((name, render_photo(world, pose, rng), metadata_for(name, pose, 0.0),
                            _lonlat(crs, pose.east, pose.north), 0.0, pose))

    log.info("rendered %d flight photos and %d views", len(photos), len(view_photos))
    cache = CachedExtraction()
    table: dict[str, Any] = {"threads": args.threads, "load_avg_start": os.getloadavg()[0],
                             "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), **info}
    # ---- index build times and recall ----
    from wildnav.features import get_extractor
    from wildnav.features.cache import read_tile_features
    from wildnav.index import build_index

    ext = get_extractor(CONF)
    for label, folder in (("40", real), ("1000", big)):
        manifest = folder.load()
        t0 = time.perf_counter()
        meta = build_index(folder, manifest, ext.name, ext.config_hash,
                           loader=lambda tile, f=folder: read_tile_features(f, tile, ext))
        table[f"index_build_s_{label}"] = time.perf_counter() - t0
        table[f"index_vectors_{label}"] = meta.total
        table[f"index_factory_{label}"] = meta.factory
        table[f"tiles_{label}"] = len(manifest.tiles)
        log.info("index %s: %s, %d vectors, %.0f s", label, meta.factory, meta.total, table[f"index_build_s_{label}"])
    loc40, rk40 = make_localizer(real, index=True, lazy=True)
    loc1000, rk1000 = make_localizer(big, index=True, lazy=True)
    cache.wrap(loc40)
    cache.wrap(loc1000)
    # recall: features of each north-up, GSD-scaled view (as the localizer makes it), ranked by the index alone
    big_manifest = big.load()
    hits = {1: 0, 3: 0, 10: 0}
    hits_textured = {1: 0, 3: 0, 10: 0}  # over the views with keypoints (a featureless view has nothing to rank)
    hits_exact = {1: 0, 3: 0}
    rank_times: dict[str, list[float]] = {"40": [], "1000": []}
    exhaustive: dict[str, list[float]] = {"40": [], "1000": []}
    n_recall = 0
    featureless = 0
    for name, image, meta, truth, _t, _pose in view_photos + [(*p, None) for p in photos]:
        cache.current = name
        view = loc1000.plan_views(image, meta)[0]
        feats = loc1000.extract_view(view)
        true_tiles = _tiles_containing(big_manifest, *truth)
        textured = len(feats) >= 8
        featureless += not textured
        for label, rk in (("40", rk40), ("1000", rk1000)):
            t0 = time.perf_counter()
            ranked = rk.tile_index.rank(feats, top_k=10)
            rank_times[label].append(time.perf_counter() - t0)
            if label == "1000":
                ids = [t for t, _ in ranked]
                for k in hits:
                    hits[k] += bool(true_tiles & set(ids[:k]))
                    hits_textured[k] += textured and bool(true_tiles & set(ids[:k]))
                exact = [s.tile for s in rk.exact(feats, ids)]
                for k in hits_exact:
                    hits_exact[k] += bool(true_tiles & set(exact[:k]))
        if n_recall < 3:  # the exhaustive mutual-NN ranking of issue 4 over every tile, for comparison
            for label, loc in (("40", loc40), ("1000", loc1000)):
                t0 = time.perf_counter()
                loc.ranker.exact(feats, list(loc.tiles))
                exhaustive[label].append(time.perf_counter() - t0)
        n_recall += 1
        log.info("recall view %s: true %s, ranked %s", name, sorted(true_tiles), ids[:3])
    table["recall_views"] = n_recall
    table["recall_featureless"] = featureless
    for k, v in hits.items():
        table[f"recall_top{k}"] = v / n_recall
        table[f"recall_textured_top{k}"] = hits_textured[k] / max(1, n_recall - featureless)
    for k, v in hits_exact.items():
        table[f"recall_rerank_top{k}"] = v / n_recall
    table["rank_s_40"] = _median(rank_times["40"])
    table["rank_s_1000"] = _median(rank_times["1000"])
    table["exhaustive_rank_s_40"] = _median(exhaustive["40"])
    table["exhaustive_rank_s_1000"] = _median(exhaustive["1000"])
    # ---- end to end: cold start on 40 and 1,000 tiles, and the flight with prior + tracking on 1,000 ----
    cold = photos[: args.cold_photos]
    runs = {
        "cold_40": run_config(loc40, cold, cache),
        "cold_1000": run_config(loc1000, cold, cache),
        "track_1000": run_config(loc1000, photos, cache, prior_mode=True),
    }
    for key, rows in runs.items():
        table[f"{key}_time_s"] = _median([r["time_s"] for r in rows])
        table[f"{key}_match_s"] = _median([r["match_s"] for r in rows])
        table[f"{key}_extract_s"] = _median([r["extract_s"] for r in rows])
        table[f"{key}_fixes"] = sum(r["status"] == "fix" for r in rows)
        table[f"{key}_n"] = len(rows)
        table[f"{key}_wrong"] = sum(r["status"] == "fix" and r["err"] > 50 for r in rows)
        table[f"{key}_searched"] = _median([r["searched"] for r in rows])
        table[f"{key}_median_err_m"] = _median([r["err"] for r in rows if r["status"] == "fix"])
    table["growth_40_to_1000"] = table["cold_1000_time_s"] / table["cold_40_time_s"]
    table["growth_match_40_to_1000"] = table["cold_1000_match_s"] / table["cold_40_match_s"]
    # ---- tracking gate: on the flight (prior mode) and on the cold results with injected wrong fixes ----
    flight_rows = runs["track_1000"]
    table["track_wrong_before"] = sum(r["raw_status"] == "fix" and r["err"] > 50 for r in flight_rows)
    table["track_wrong_after"] = sum(r["status"] == "fix" and r["err"] > 50 for r in flight_rows)
    correct = [r["raw_status"] == "fix" and r["err"] <= 50 for r in flight_rows]
    table["track_correct_before"] = sum(correct)
    table["track_correct_lost"] = sum(c and r["status"] != "fix" for c, r in zip(correct, flight_rows, strict=True))
    inj = [dict(r, status=r["raw_status"]) for r in flight_rows]
    irng = np.random.default_rng(5)
    injected = 0
    for i, r in enumerate(inj):
        if r["status"] == "fix" and i > 0 and i % 4 == 0:  # every 4th fix replaced by a confident wrong one
            from wildnav.geo import GEOD

            lon, lat, _ = GEOD.fwd(r["lon"], r["lat"], irng.uniform(0, 360), irng.uniform(80, 1500))
            r["lon"], r["lat"], r["err"] = lon, lat, 999.0
            injected += 1
    igate = track_filter(inj)
    table["inject_wrong"] = injected
    table["inject_wrong_after"] = sum(g and r["err"] > 50 for g, r in zip(igate, inj, strict=True))
    icorrect = [r["status"] == "fix" and r["err"] <= 50 for r in inj]
    table["inject_correct_lost"] = sum(c and not g for c, g in zip(icorrect, igate, strict=True))
    table["inject_correct"] = sum(icorrect)
    # ---- per-fix sigma against truth ----
    fixes = [r for rows in runs.values() for r in rows if r["raw_status"] == "fix" and r["sigma"]]
    table["sigma_fixes"] = len(fixes)
    table["sigma_within_2"] = float(np.mean([r["err"] <= 2 * r["sigma"] for r in fixes])) if fixes else float("nan")
    table["sigma_median_m"] = _median([r["sigma"] for r in fixes])
    # ---- memory: a fresh process with the 1,000-tile map at flight time ----
    table.update({f"mem_{k}": v for k, v in measure_memory(big.root, args.threads).items()})
    table["load_avg_end"] = os.getloadavg()[0]
    (OUT / "scale_results.json").write_text(json.dumps({"table": table, "runs": runs}, indent=1, default=str))
    finish(table, args.no_record)


def measure_memory(map_dir: Path, threads: int) -> dict[str, Any]:
    """Run the memory probe in a fresh process."""
    out = subprocess.run([sys.executable, __file__, "--memory-probe", str(map_dir), "--threads", str(threads)],
                         capture_output=True, text=True, check=False)
    try:
        return json.loads(out.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        log.warning("memory probe failed: %s", out.stderr[-2000:])
        return {"peak_rss_mb": float("nan")}


def finish(table: dict[str, Any], no_record: bool) -> None:
    text = format_table(table)
    print(text)
    note = map_note(table)
    print(note)
    if not no_record:
        record(text, note)


def format_table(t: dict[str, Any]) -> str:
    def ok(cond: bool) -> str:
        return "yes" if cond else "**no**"

    lines = [
        f"Measured with `.venv/bin/python bench/bench_scale.py --photos {t['track_1000_n']} "
        f"--cold-photos {t['cold_40_n']} --views {t['recall_views'] - t['track_1000_n']}"
        f"{'' if t.get('grid', f'{BIG_COLS}x{BIG_ROWS}') == f'{BIG_COLS}x{BIG_ROWS}' else ' --grid ' + t['grid']}` "
        f"({t['threads']} CPU threads; load average {t['load_avg_start']:.1f} at start, {t['load_avg_end']:.1f} at "
        f"end, on 2 cores; {t.get('when', 'date not recorded')}). Medians per photo.",
        "",
        "| measure | value | goal | met |",
        "|---|---|---|---|",
        f"| tiles (real map / big map) | {t['tiles_40']} / {t['tiles_1000']} | 40 / 1,000 | |",
        f"| distinct tile files / caches in the big map (sha256) | {t.get('distinct_tile_files', 'n/a')} / "
        f"{t.get('distinct_caches', 'n/a')} | 1,000 / 1,000 | "
        f"{ok(t.get('distinct_tile_files') == t.get('distinct_caches') == t['tiles_1000'])} |",
        f"| index: vectors, factory (big map) | {t['index_vectors_1000']}, {t['index_factory_1000']} | | |",
        f"| index build time (real / big map) | {t['index_build_s_40']:.1f} s / {t['index_build_s_1000']:.1f} s | | |",
        f"| index ranking time per photo (real / big map) | {t['rank_s_40'] * 1000:.0f} ms / "
        f"{t['rank_s_1000'] * 1000:.0f} ms | | |",
        f"| exhaustive mutual-NN ranking over every tile (issue 4), for comparison (real / big map) | "
        f"{t['exhaustive_rank_s_40']:.2f} s / {t['exhaustive_rank_s_1000']:.2f} s | | |",
        f"| recall of the true tile, big map, index top-1 / top-3 / top-10 ({t['recall_views']} views, "
        f"{t.get('recall_featureless', 'n/a')} of them with < 8 keypoints) | "
        f"{t['recall_top1']:.1%} / {t['recall_top3']:.1%} / {t['recall_top10']:.1%} | top-10 >= 95 % | "
        f"{ok(t['recall_top10'] >= 0.95)} |",
        f"| recall over the {t['recall_views'] - t.get('recall_featureless', 0)} views with keypoints, index "
        f"top-1 / top-3 / top-10 | {t.get('recall_textured_top1', float('nan')):.1%} / "
        f"{t.get('recall_textured_top3', float('nan')):.1%} / {t.get('recall_textured_top10', float('nan')):.1%} "
        f"| top-10 >= 95 % | {ok(t.get('recall_textured_top10', 0.0) >= 0.95)} (a view without keypoints has "
        f"nothing to rank: it is `no_fix:few_features`) |",
        f"| recall after exact re-ranking of the top-10, top-1 / top-3 (top-3 go to LightGlue) | "
        f"{t['recall_rerank_top1']:.1%} / {t['recall_rerank_top3']:.1%} | | |",
    ]
    for key, label in (("cold_40", "cold start, real map"), ("cold_1000", "cold start, big map"),
                       ("track_1000", "prior + tracking, big map")):
        goal = "<= 1 s" if key == "track_1000" else ("<= 3 s" if key == "cold_1000" else "")
        lim = 1.0 if key == "track_1000" else 3.0
        lines.append(
            f"| {label}: time per photo (extraction + ranking + matching) | {t[key + '_time_s']:.2f} s "
            f"(extraction {t[key + '_extract_s']:.2f} s, rest {t[key + '_match_s']:.2f} s); tiles searched "
            f"{t[key + '_searched']:.0f}; fixes {t[key + '_fixes']}/{t[key + '_n']}, wrong {t[key + '_wrong']}, "
            f"median error {t[key + '_median_err_m']:.1f} m | {goal} | "
            f"{ok(t[key + '_time_s'] <= lim) if goal else ''} |"
        )
    lines += [
        f"| growth of time per photo, 40 -> 1,000 tiles (total / without extraction) | "
        f"{t['growth_40_to_1000']:.2f}x / {t['growth_match_40_to_1000']:.2f}x | <= 1.5x | "
        f"{ok(t['growth_40_to_1000'] <= 1.5)} |",
        f"| flight-time memory, big map with index (fresh process: RSS after loading / peak RSS) | "
        f"{t.get('mem_rss_loaded_mb', float('nan')):.0f} MB / {t['mem_peak_rss_mb']:.0f} MB | "
        f"<= 2 GB | {ok(t['mem_peak_rss_mb'] <= 2048)} |",
        f"| tracking: wrong fixes (> 50 m) reported as fix, before -> after the gate | "
        f"{t['track_wrong_before']} -> {t['track_wrong_after']} | 0 after | {ok(t['track_wrong_after'] == 0)} |",
        f"| tracking: correct fixes lost to the gate | {t['track_correct_lost']} of {t['track_correct_before']} | "
        f"<= 2 % | {ok(t['track_correct_lost'] <= 0.02 * max(1, t['track_correct_before']))} |",
        f"| tracking with {t['inject_wrong']} injected wrong fixes (80-1500 m off): still reported / correct lost | "
        f"{t['inject_wrong_after']} / {t['inject_correct_lost']} of {t['inject_correct']} | 0 / <= 2 % | "
        f"{ok(t['inject_wrong_after'] == 0 and t['inject_correct_lost'] <= 0.02 * max(1, t['inject_correct']))} |",
        f"| per-fix sigma: share of errors within 2 sigma ({t['sigma_fixes']} fixes), median sigma | "
        f"{t['sigma_within_2']:.1%}, {t['sigma_median_m']:.2f} m | ~95 % | |",
    ]
    return "\n".join(lines)


BEFORE = "### before (hard-linked distractors)"


def record(text: str, note: str) -> None:
    """Replace the "scale" section of bench/RESULTS.md (created when missing), keeping its "before" sub-section.

    The first run with distinct distractors keeps the previous section (distractors hard-linked to a few tiles)
    as that sub-section, for comparison.
    """
    try:
        from bench.results_md import RESULTS, record_section
    except ModuleNotFoundError:  # run as a script: bench/ itself is on sys.path
        from results_md import RESULTS, record_section

    old = RESULTS.read_text(encoding="utf-8") if RESULTS.is_file() else ""
    start = old.find("\n## scale\n")
    before = ""
    if start >= 0:
        end = old.find("\n## ", start + 1)
        body = old[start + len("\n## scale\n"):end if end >= 0 else len(old)].strip()
        before = body[body.index(BEFORE):] if BEFORE in body else (
            f"{BEFORE}\n\nThe previous run, for comparison: its distractor cells held hard links to the few "
            f"tiles and caches of one small generator world, each repeated many times.\n\n{body}" if body else "")
    record_section("scale", f"### distinct distractors (every tile different)\n\n{note}\n\n{text}\n\n{before}")


def map_note(t: dict[str, Any]) -> str:
    """How the bench maps were made, with their actual tile counts."""
    n_real, n_big = t["tiles_40"], t["tiles_1000"]
    grid = t.get("grid", f"{BIG_COLS}x{BIG_ROWS}").replace("x", " x ")
    areas = t.get("distractor_areas", {})
    worlds = t.get("distractor_worlds", {})
    area_text = (f"{sum(areas.values())} tiles of the {len(areas)} real satellite mosaics of "
                 f"`../shared/data/real/areas` ({', '.join(f'{k} {v}' for k, v in areas.items())}) built at {GSD} m/px "
                 "and ") if areas else "(../shared/data/real/areas absent: generator worlds only) "
    return (
        "How the maps were made (bench/bench_scale.py): the real map is a synthetic world (seed 11, "
        f"{WORLD_PX[0]}x{WORLD_PX[1]} px at {GSD} m/px, EPSG:3067) built by `tilegen.build.build_map` into "
        f"{n_real} tiles of 1400x1200 px (25 % overlap) with real ALIKED caches (default `aliked` configuration). "
        f"The {n_big}-tile map is a {grid} grid with the same tile spacing: the {n_real} real tiles "
        f"in the middle at their true positions, and {n_big - n_real} distractor cells, each holding a different "
        f"real tile with its real ALIKED cache, built the same way: {area_text}"
        f"{sum(worlds.values())} tiles of {len(worlds)} generator worlds of other seeds "
        f"({', '.join(str(s) for s in worlds)}), shuffled over the grid under new tile ids and footprints. No tile "
        f"repeats: {t.get('distinct_caches', '?')} distinct caches and {t.get('distinct_tile_files', '?')} distinct "
        f"tile files (sha256) for the {n_big} cells. Photos: 1024x768 views "
        f"(H20T wide FOV) rendered from the real world raster at ~{ALTITUDE:.0f} m with a known heading, gimbal "
        "pitch/roll jitter of a few degrees, gain/gamma/colour cast, blur and noise; the flight moves at "
        f"{SPEED:.0f} m/s with a photo every {INTERVAL_S:.0f} s."
    )


if __name__ == "__main__":
    main()
