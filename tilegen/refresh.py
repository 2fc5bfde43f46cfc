"""``tilegen refresh``: a map's imagery refreshed from a flight's own fixed photos, as a new dated layer.

Input: a map folder, the flight's photos and the ``results.csv`` of their ``wildnav run`` (its ``homography``
column: photo pixel -> pixel of the fix's tile). Every fix above the bars (confidence, sigma, inliers) that agrees
with its homography and with its neighbours along the flight (:func:`screen_fixes`) is projected into each grid
tile it covers, through that homography and the tiles' affine transforms (one map CRS: no reprojection), at the
tile's ground resolution, with its validity mask. Where photos overlap, each tile pixel comes from the photo that
sees it nearest its centre (weighted by the fix's confidence).

The projected tiles become ``layers/<name>/`` (:mod:`wildnav.mapformat.layers`): a map folder of the touched tiles
with their feature caches (every extractor the map has, or those asked for) and tile index (where the map has
one). The map's original tiles and caches are never written; ``map.json`` gets the layer's record (provenance:
flight, results CSV and its sha256, bars, per-tile photos, coverage and stale score) and format version 2.

It is resumable: the layer's own ``map.json`` is saved after every tile (atomically, as every file); a re-run
with the same inputs keeps the tiles already written and writes the rest; the map names the layer only once it
is complete. A re-run with other inputs under the same layer name is refused.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import math
import time
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from affine import Affine

import tilegen
from tilegen.tiffio import write_tile_tiff
from wildnav.errors import InvalidInputError, MapFormatError
from wildnav.features.cache import features_summary, read_tile_image, write_tile_features
from wildnav.features.loading import get_extractor
from wildnav.features.registry import level_base
from wildnav.geo import GEOD, WGS84, transformer
from wildnav.index import build_index, index_paths
from wildnav.mapformat import (
    LAYERS_DIR,
    LayerFolder,
    LayerRecord,
    MapFolder,
    MapManifest,
    TileRecord,
    check_layer_name,
    layer_records,
    sha256_file,
    split_layered_id,
)
from wildnav.photos import capture_time, find_photos, load_photo

log = logging.getLogger(__name__)

#: results.csv columns a refresh reads (``wildnav run`` writes them; ``homography`` since issue 22)
REQUIRED_COLUMNS = ("filename", "status", "latitude", "longitude", "confidence", "inliers", "tile", "sigma_m",
                    "homography")  # fmt: skip
MIN_TILE_COVERAGE = 0.02  # a tile the flight saw less of than this share gets no layer tile
KEYPOINT_MARGIN_PX = 8  # tile keypoints this close to the edge of the projected photos are dropped (seams)
STALE_BLOCK_PX = 32  # staleness is judged on blocks of this many tile pixels
_STATE_KEYS = ("quality", "skipped")  # what a layer's settings record of its progress (not of its inputs)


@dataclass(frozen=True)
class RefreshConfig:
    """The bars a fix must pass to enter the map, and how its neighbours are checked.

    Defaults: ``wildnav run`` fixes at 0.5; a fix that becomes map imagery for every later flight must be surer,
    so 0.9 (the calibrated probability that a fix is right, docs/run.md); sigma 3 m (20 px at 0.15 m: a layer
    misplaced by more would move later fixes by as much); 50 inliers (the bench's right fixes have 60-450, the
    acceptance floor is far lower). Neighbours: the ``neighbours`` fixes before and after in capture time; a fix
    must be reachable from most of them at ``max_speed_mps``, and lie near the path most pairs of them predict
    (linear in time: off by at most ``max_accel_mps2`` / 2 x dt1 x dt2, the bound for a bounded acceleration),
    both plus 3 sigma and ``slack_m``; else it is refused.
    """

    min_confidence: float = 0.9
    max_sigma_m: float = 3.0
    min_inliers: int = 50
    max_speed_mps: float = 25.0
    max_accel_mps2: float = 3.0
    neighbours: int = 2
    slack_m: float = 5.0
    time_resolution_s: float = 1.0  # EXIF capture times have 1 s resolution
    agree_m: float = 25.0  # the homography's ground point of the photo centre vs the fix (at least; tilt moves it)

    def check(self) -> None:
        if not 0.0 <= self.min_confidence <= 1.0:
            raise InvalidInputError(f"--min-confidence must be in [0, 1], got {self.min_confidence}")
        if not self.max_sigma_m > 0:
            raise InvalidInputError(f"--max-sigma must be positive metres, got {self.max_sigma_m}")
        if self.min_inliers < 4:
            raise InvalidInputError(f"--min-inliers must be at least 4, got {self.min_inliers}")
        if not self.max_speed_mps > 0:
            raise InvalidInputError(f"--max-speed must be positive, got {self.max_speed_mps}")
        if not self.max_accel_mps2 > 0:
            raise InvalidInputError(f"--max-accel must be positive, got {self.max_accel_mps2}")
        if self.neighbours < 1:
            raise InvalidInputError(f"--neighbours must be at least 1, got {self.neighbours}")

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class PhotoFix:
    """One fixed photo of results.csv: where it is, how sure, and its homography (photo px -> ``tile`` px)."""

    filename: str
    path: Path
    latitude: float
    longitude: float
    confidence: float
    inliers: int
    sigma_m: float | None
    tile: str
    layer: str
    h: np.ndarray
    t: float | None = None  # capture time, POSIX seconds


@dataclass
class RefreshReport:
    """What :func:`refresh_map` did."""

    layer: str
    used: list[str] = field(default_factory=list)  # photos projected into the layer
    refused: dict[str, str] = field(default_factory=dict)  # photo -> reason
    written: list[str] = field(default_factory=list)  # layer tiles written by this run
    kept: list[str] = field(default_factory=list)  # layer tiles an earlier (interrupted) run wrote
    quality: dict[str, dict[str, Any]] = field(default_factory=dict)
    seconds: float = 0.0

    def lines(self) -> list[str]:
        out = [f"layer {self.layer}: {len(self.used)} photo(s) used, {len(self.refused)} refused; "
               f"{len(self.written)} tile(s) written, {len(self.kept)} kept from an earlier run ({self.seconds:.1f} s)"]
        reasons: dict[str, int] = {}
        for why in self.refused.values():
            key = why.split(":", 1)[0]
            reasons[key] = reasons.get(key, 0) + 1
        if reasons:
            out.append("refused: " + ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())))
        for tid, q in sorted(self.quality.items()):
            out.append(f"tile {tid}: {q['photos']} photo(s), covered {q['coverage']:.0%}, stale {q['stale']:.2f}")
        return out


# -- reading the flight --------------------------------------------------------------------------------------


def parse_homography(text: str) -> np.ndarray | None:
    """The (3, 3) homography of a ``homography`` cell (9 numbers, row-major), or None when empty or malformed."""
    vals = text.split()
    if len(vals) != 9:
        return None
    try:
        h = np.array([float(v) for v in vals], np.float64).reshape(3, 3)
    except ValueError:
        return None
    return h if np.all(np.isfinite(h)) and abs(np.linalg.det(h)) > 1e-12 else None


def read_fixes(results: Path, photos: Sequence[Path]) -> tuple[list[PhotoFix], dict[str, str]]:
    """The fixes of ``results`` whose photo is among ``photos``; the other rows with why they are not used."""
    try:
        text = results.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InvalidInputError(f"cannot read results {results}: {exc}") from exc
    reader = csv.DictReader(io.StringIO(text))
    missing = [c for c in REQUIRED_COLUMNS if c not in (reader.fieldnames or [])]
    if missing:
        hint = " (a results.csv of an older wildnav run: re-run `wildnav run` to get its homographies)" \
            if missing == ["homography"] or "homography" in missing else ""  # fmt: skip
        raise InvalidInputError(f"results {results} lacks the column(s) {', '.join(missing)}{hint}")
    by_name = {p.name.lower(): p for p in photos}
    fixes: list[PhotoFix] = []
    refused: dict[str, str] = {}
    for row in reader:
        name = (row.get("filename") or "").strip()
        if not name:
            continue
        if row["status"] != "fix":
            refused[name] = f"not_a_fix: {row['status']}"
            continue
        path = by_name.get(Path(name).name.lower())
        if path is None:
            refused[name] = "photo_missing: not in the photos folder"
            continue
        h = parse_homography(row.get("homography") or "")
        try:
            lat, lon = float(row["latitude"]), float(row["longitude"])
            conf, inl = float(row["confidence"]), int(row["inliers"])
            sigma = float(row["sigma_m"]) if (row.get("sigma_m") or "").strip() else None
        except ValueError as exc:
            refused[name] = f"bad_row: {exc}"
            continue
        if h is None:
            refused[name] = "no_homography: the row has no usable homography"
            continue
        tile, layer = split_layered_id((row.get("tile") or "").strip())
        fixes.append(PhotoFix(name, path, lat, lon, conf, inl, sigma, tile, row.get("layer") or layer, h))
    return fixes, refused


# -- which fixes may enter the map ---------------------------------------------------------------------------


def _tile_affine(manifest: MapManifest, tid: str) -> Affine:
    return manifest.tile(tid).affine


def _to_matrix(a: Affine) -> np.ndarray:
    return np.array([[a.a, a.b, a.c], [a.d, a.e, a.f], [0.0, 0.0, 1.0]], np.float64)


def photo_to_map(fix: PhotoFix, manifest: MapManifest) -> np.ndarray:
    """(3, 3) photo px -> map CRS (x, y) of a fix: its homography, then its tile's affine transform."""
    return _to_matrix(_tile_affine(manifest, fix.tile)) @ fix.h


def _project(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    q = np.c_[pts, np.ones(len(pts))] @ m.T
    return q[:, :2] / q[:, 2:3]


def screen_fixes(
    fixes: list[PhotoFix], manifest: MapManifest, config: RefreshConfig, sizes: dict[str, tuple[int, int]]
) -> tuple[list[PhotoFix], dict[str, str]]:
    """The fixes that may enter the map, and the others with the reason: the bars, the homography's own ground
    point, and the neighbours along the flight (a wrong fix can never enter the map: a photo that cannot be
    checked against two neighbours at least is refused)."""
    refused: dict[str, str] = {}
    to_ll = transformer(manifest.crs, WGS84)
    passed: list[PhotoFix] = []
    for f in fixes:
        if f.tile not in {t.id for t in manifest.tiles}:
            refused[f.filename] = f"unknown_tile: {f.tile} is not a tile of this map"
        elif f.confidence < config.min_confidence:
            refused[f.filename] = f"low_confidence: {f.confidence:.3f} < {config.min_confidence:g}"
        elif f.sigma_m is None or not math.isfinite(f.sigma_m):
            refused[f.filename] = "no_sigma: the row has no sigma_m"
        elif f.sigma_m > config.max_sigma_m:
            refused[f.filename] = f"high_sigma: {f.sigma_m:.2f} m > {config.max_sigma_m:g} m"
        elif f.inliers < config.min_inliers:
            refused[f.filename] = f"few_inliers: {f.inliers} < {config.min_inliers}"
        elif f.t is None:
            refused[f.filename] = "no_capture_time: cannot be checked against its neighbours"
        else:
            w, h = sizes[f.filename]
            m = photo_to_map(f, manifest)
            corners = _project(m, np.array([[0, 0], [w, 0], [w, h], [0, h], [w / 2, h / 2]], float))
            if not np.all(np.isfinite(corners)):
                refused[f.filename] = "bad_homography: the photo does not project onto the ground"
                continue
            lon, lat = to_ll.transform(corners[:, 0], corners[:, 1])
            diag = GEOD.inv(lon[0], lat[0], lon[2], lat[2])[2]
            off = GEOD.inv(f.longitude, f.latitude, lon[4], lat[4])[2]
            if off > max(config.agree_m, 0.25 * diag):
                refused[f.filename] = f"homography_disagrees: its photo centre lies {off:.0f} m from the fix"
                continue
            passed.append(f)
    passed.sort(key=lambda f: (f.t or 0.0, f.filename))
    to_map = transformer(WGS84, manifest.crs)
    xy = np.array([to_map.transform(f.longitude, f.latitude) for f in passed], float).reshape(-1, 2)
    k = config.neighbours
    ts = np.array([f.t or 0.0 for f in passed], float)
    sig = np.array([f.sigma_m or 0.0 for f in passed], float)
    accepted = []
    for i, f in enumerate(passed):
        near = [j for j in range(max(0, i - k), min(len(passed), i + k + 1)) if j != i]
        if len(near) < 2:
            refused[f.filename] = f"unchecked: {len(near)} neighbour(s) along the flight, 2 needed to check it"
            continue
        reach = 0
        for j in near:  # reachable at the maximum speed
            dt = max(abs(ts[i] - ts[j]), config.time_resolution_s)
            allowed = config.max_speed_mps * dt + 3.0 * math.hypot(sig[i], sig[j]) + config.slack_m
            reach += float(np.hypot(*(xy[i] - xy[j]))) <= allowed
        pairs = fits = 0
        for a in range(len(near)):  # on the path two neighbours predict, within the maximum acceleration
            for b in range(a + 1, len(near)):
                j, jj = near[a], near[b]
                if abs(ts[jj] - ts[j]) < config.time_resolution_s:
                    continue
                u = (ts[i] - ts[j]) / (ts[jj] - ts[j])
                pred = xy[j] + u * (xy[jj] - xy[j])
                d1 = max(abs(ts[i] - ts[j]), config.time_resolution_s)
                d2 = max(abs(ts[i] - ts[jj]), config.time_resolution_s)
                allowed = (0.5 * config.max_accel_mps2 * d1 * d2 + 3.0 * math.sqrt(sig[i] ** 2 + sig[j] ** 2
                           + sig[jj] ** 2) + config.slack_m)  # fmt: skip
                pairs += 1
                fits += float(np.hypot(*(xy[i] - pred))) <= allowed
        if 2 * reach <= len(near):
            refused[f.filename] = (f"disagrees_with_neighbours: reachable from {reach} of its {len(near)} neighbours "
                                   f"at {config.max_speed_mps:g} m/s")  # fmt: skip
        elif pairs and 2 * fits <= pairs:
            refused[f.filename] = (f"disagrees_with_neighbours: off the path {pairs - fits} of {pairs} pairs of its "
                                   f"neighbours predict (within {config.max_accel_mps2:g} m/s^2)")  # fmt: skip
        else:
            accepted.append(f)
    return accepted, refused


# -- projecting photos into tiles ----------------------------------------------------------------------------


def _touched(m_tile: np.ndarray, w: int, h: int, tw: int, th: int) -> bool:
    c = _project(m_tile, np.array([[0, 0], [w, 0], [w, h], [0, h]], float))
    if not np.all(np.isfinite(c)):
        return False
    return bool(c[:, 0].max() > 0 and c[:, 0].min() < tw and c[:, 1].max() > 0 and c[:, 1].min() < th)


def photo_to_tile(fix: PhotoFix, manifest: MapManifest, tile: TileRecord) -> np.ndarray:
    """(3, 3) photo px -> px of grid ``tile`` (through the map CRS: the fix tile's and this tile's affines)."""
    return np.linalg.inv(_to_matrix(tile.affine)) @ photo_to_map(fix, manifest)


class _PhotoCache:
    """Decoded photos, a few at a time (a photo meets at most a few tiles, which are written in order)."""

    def __init__(self, size: int = 8) -> None:
        self.size = size
        self._lru: OrderedDict[Path, np.ndarray] = OrderedDict()

    def get(self, path: Path) -> np.ndarray:
        img = self._lru.get(path)
        if img is None:
            img, _ = load_photo(path)
            self._lru[path] = img
            if len(self._lru) > self.size:
                self._lru.popitem(last=False)
        self._lru.move_to_end(path)
        return img


def composite_tile(
    tile: TileRecord, contributions: Sequence[tuple[PhotoFix, np.ndarray]], photos: _PhotoCache
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tile's pixels from the photos that cover it: (HxWx3 uint8 RGB, HxW bool valid, HxW int16 photo index
    of each pixel, -1 where none)."""
    tw, th = tile.width, tile.height
    rgb = np.zeros((th, tw, 3), np.uint8)
    best = np.zeros((th, tw), np.float32)
    owner = np.full((th, tw), -1, np.int16)
    for idx, (fix, m) in enumerate(contributions):
        img = photos.get(fix.path)
        h, w = img.shape[:2]
        jac = m[:2, :2] / m[2, 2] if abs(m[2, 2]) > 1e-12 else m[:2, :2]
        scale = math.sqrt(abs(float(np.linalg.det(jac))))  # tile px per photo px, about the photo centre
        if 0 < scale < 0.75:  # photo finer than the tile: average it down first (no aliasing)
            f = scale
            img = cv2.resize(img, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)
            m = m @ np.diag([w / img.shape[1], h / img.shape[0], 1.0])
            h, w = img.shape[:2]
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r = np.hypot((xx - w / 2) / (w / 2), (yy - h / 2) / (h / 2)) / math.sqrt(2.0)
        weight = np.clip(1.0 - r, 0.02, 1.0).astype(np.float32) * np.float32(max(fix.confidence, 1e-3))
        warped = cv2.warpPerspective(img, m, (tw, th), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        wt = cv2.warpPerspective(weight, m, (tw, th), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        inside = cv2.warpPerspective(np.ones((h, w), np.uint8), m, (tw, th), flags=cv2.INTER_NEAREST,
                                     borderMode=cv2.BORDER_CONSTANT)  # fmt: skip
        inside = cv2.erode(inside, np.ones((5, 5), np.uint8)) > 0  # interpolation against the photo's border
        take = inside & (wt > best)
        rgb[take] = warped[take]
        best[take] = wt[take]
        owner[take] = idx
    valid = owner >= 0
    rgb[~valid] = 0
    return rgb, valid, owner


def stale_share(layer_rgb: np.ndarray, layer_valid: np.ndarray, base_rgb: np.ndarray, base_valid: np.ndarray,
                block: int = STALE_BLOCK_PX) -> tuple[float, float]:
    """``(stale, covered)``: the share of the tile's valid area where the projected photos disagree with the
    original imagery, and the share they cover.

    The photos' exposure is first matched to the tile (gain and offset per channel over the overlap), then each
    ``block`` x ``block`` block seen by both disagrees when its mean colour differs by more than 12 % of the
    range, or, where both are textured (grey std > 4), when their grey levels correlate below 0.5."""
    both = layer_valid & base_valid
    area = max(int(base_valid.sum()), 1)
    if both.sum() < block * block:
        return 0.0, float(both.sum()) / area
    a = layer_rgb.astype(np.float32)
    b = base_rgb.astype(np.float32)
    for c in range(3):
        ma, sa = a[..., c][both].mean(), a[..., c][both].std() + 1e-3
        mb, sb = b[..., c][both].mean(), b[..., c][both].std() + 1e-3
        a[..., c] = (a[..., c] - ma) * (sb / sa) + mb
    ga, gb = a.mean(axis=2), b.mean(axis=2)
    th, tw = both.shape
    disagree = 0
    for y in range(0, th - block + 1, block):
        for x in range(0, tw - block + 1, block):
            m = both[y:y + block, x:x + block]
            if m.mean() < 0.5:
                continue
            pa, pb = a[y:y + block, x:x + block][m], b[y:y + block, x:x + block][m]
            bad = float(np.abs(pa.mean(axis=0) - pb.mean(axis=0)).max()) > 0.12 * 255
            qa, qb = ga[y:y + block, x:x + block][m], gb[y:y + block, x:x + block][m]
            if not bad and qa.std() > 4 and qb.std() > 4:
                bad = float(np.corrcoef(qa, qb)[0, 1]) < 0.5
            disagree += int(m.sum()) if bad else 0
    return disagree / area, float(both.sum()) / area


# -- the command ---------------------------------------------------------------------------------------------


def _now() -> str:
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def map_confs(folder: MapFolder, manifest: MapManifest, extractors: Iterable[str] | None, levels: bool = True
              ) -> list[str]:
    """The extractor confs the layer gets caches of: those asked for (with their pyramid levels the map has, unless
    ``levels`` is False), else every conf the map has caches of."""
    have = [c for c in manifest.features if folder.features_dir(c).is_dir()]
    if not extractors:
        if not have:
            raise MapFormatError(f"map {folder.root} has no feature caches: a refreshed layer could not be matched")
        return have
    wanted = sorted({c for c in have if levels and level_base(c) in set(extractors)} | set(extractors))
    missing = [c for c in wanted if c not in have]
    if missing:
        raise InvalidInputError(f"map {folder.root} has no {missing[0]} caches (it has {', '.join(have) or 'none'})")
    return wanted


def _layer_manifest(manifest: MapManifest, name: str, settings: dict[str, Any], tiles: list[TileRecord],
                    missing: list[str], created: str) -> MapManifest:
    return MapManifest(
        name=name, crs=manifest.crs, gsd_m=manifest.gsd_m, tile_width=manifest.tile_width,
        tile_height=manifest.tile_height, overlap=manifest.overlap, bbox=manifest.bbox,
        sources=[{"kind": "refresh", "source": settings["flight"]["photos"], "attribution": "the flight's own photos"}],
        settings=settings, settings_hash=hashlib.sha256(repr(sorted(settings.items())).encode()).hexdigest()[:16],
        tool_version=f"tilegen {tilegen.__version__}", created=created, updated=_now(), complete=not missing,
        missing=sorted(missing), grid=dict(manifest.grid), features={}, tiles=sorted(tiles, key=lambda t: t.id),
    )  # fmt: skip


def _default_layer_name(manifest: MapManifest, captured: str, results_sha: str, root: Path) -> str:
    """The capture date of the flight (``YYYY-MM-DD``), with ``-2``, ``-3``, ... when another flight took it."""
    date = captured[:10] or datetime.now(timezone.utc).strftime("%Y-%m-%d")
    taken = {r.name: r.flight.get("results_sha256") for r in layer_records(manifest)}
    for i in range(1, 1000):
        name = date if i == 1 else f"{date}-{i}"
        lf = root / LAYERS_DIR / name / "map.json"
        if name in taken:
            if taken[name] == results_sha:
                return name
            continue
        if not lf.is_file():
            return name
        try:
            flight = LayerFolder(MapFolder(root), name).load().settings.get("flight", {})
            if flight.get("results_sha256") == results_sha:
                return name  # an interrupted refresh of this same flight: resume it
        except MapFormatError:
            pass
    raise InvalidInputError(f"map {root} has too many layers dated {date}; name one with --layer")


def refresh_map(
    map_dir: str | Path,
    photos: Sequence[str | Path],
    results: str | Path,
    *,
    config: RefreshConfig | None = None,
    layer: str | None = None,
    extractors: Iterable[str] | None = None,
    levels: bool = True,
    device: str = "cpu",
    progress: bool = False,
) -> RefreshReport:
    """Refresh ``map_dir`` from the fixed photos of a flight (module docstring); returns what was done."""
    t0 = time.perf_counter()
    cfg = config or RefreshConfig()
    cfg.check()
    folder = MapFolder(map_dir)
    if Path(map_dir).is_file():
        raise InvalidInputError(f"{map_dir} is a file: refresh takes a map folder (maps/NAME), not a bundle")
    manifest = folder.load()
    if not manifest.complete or manifest.missing:
        raise InvalidInputError(f"map {map_dir} is incomplete ({len(manifest.missing)} tile(s) missing): finish its "
                                "build before refreshing it")  # fmt: skip
    results = Path(results)
    photo_paths = find_photos(photos)
    if not photo_paths:
        raise InvalidInputError(f"no photos found in {', '.join(str(p) for p in photos)}")
    fixes, refused = read_fixes(results, photo_paths)
    sizes: dict[str, tuple[int, int]] = {}
    for f in fixes:
        dt = capture_time(f.path)
        f.t = dt.replace(tzinfo=dt.tzinfo or timezone.utc).timestamp() if dt is not None else None
        sizes[f.filename] = _photo_size(f.path)
    accepted, more = screen_fixes(fixes, manifest, cfg, sizes)
    refused.update(more)
    if not accepted:
        first = next(iter(refused.items()), ("-", "no rows"))
        raise InvalidInputError(f"no fix of {results} may enter the map ({len(refused)} refused; first: {first[0]}: "
                                f"{first[1]})")  # fmt: skip
    confs = map_confs(folder, manifest, extractors, levels)
    results_sha = sha256_file(results)
    captured = _iso(max(f.t or 0.0 for f in accepted))
    name = check_layer_name(layer) if layer else _default_layer_name(manifest, captured, results_sha, folder.root)
    if any(r.name == name for r in layer_records(manifest)):
        rec = next(r for r in layer_records(manifest) if r.name == name)
        if rec.flight.get("results_sha256") == results_sha:
            report = RefreshReport(name, used=[f.filename for f in accepted], refused=refused, kept=list(rec.tiles),
                                   quality=rec.quality, seconds=time.perf_counter() - t0)  # fmt: skip
            return report  # done already
        raise InvalidInputError(f"map {map_dir} has a layer {name} from another flight; choose another --layer")
    settings = {
        "kind": "refresh", "layer": name,
        "flight": {"photos": ", ".join(str(p) for p in photos), "results": str(results),
                   "results_sha256": results_sha, "photos_used": sorted(f.filename for f in accepted)},
        "thresholds": cfg.to_json(), "features": confs, "map_settings_hash": manifest.settings_hash,
    }  # fmt: skip
    lf = LayerFolder(folder, name)
    created = _now()
    previous: dict[str, TileRecord] = {}
    old_state: dict[str, Any] = {}
    if lf.exists():
        old = lf.load()
        old_state = {k: old.settings.get(k) for k in _STATE_KEYS}
        if {k: v for k, v in old.settings.items() if k not in _STATE_KEYS} != json.loads(json.dumps(settings)):
            raise InvalidInputError(f"{lf.root} holds a refresh from other inputs (photos, results or bars); choose "
                                    "another --layer, or delete that folder")  # fmt: skip
        created = old.created
        for t in old.tiles:
            if lf.is_file(lf.tile_path(t)) and sha256_file(lf.tile_path(t)) == t.sha256 and all(
                    lf.is_file(lf.cache_path(c, t.id)) for c in confs):
                previous[t.id] = t
    # which tiles each accepted photo covers
    plan: dict[str, list[tuple[PhotoFix, np.ndarray]]] = {}
    for f in accepted:
        w, h = sizes[f.filename]
        for t in manifest.tiles:
            m = photo_to_tile(f, manifest, t)
            if _touched(m, w, h, t.width, t.height):
                plan.setdefault(t.id, []).append((f, m))
    lf.tiles_dir.mkdir(parents=True, exist_ok=True)
    for p in lf.tiles_dir.iterdir():
        if p.name.startswith(".") and ".part" in p.name:
            p.unlink(missing_ok=True)
    records = dict(previous)
    quality: dict[str, dict[str, Any]] = {k: v for k, v in (old_state.get("quality") or {}).items() if k in previous}
    skipped: set[str] = {str(s) for s in old_state.get("skipped") or []}
    todo = [tid for tid in sorted(plan) if tid not in previous and tid not in skipped]
    exts = [get_extractor(c, device=device) for c in confs]
    report = RefreshReport(name, used=[f.filename for f in accepted], refused=refused, kept=sorted(previous))
    cache = _PhotoCache()
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=f"refresh {name}", unit="tile", dynamic_ncols=True)

    def save() -> None:  # the layer's own map.json, after every tile: what a re-run resumes from
        s = dict(settings, quality=quality, skipped=sorted(skipped))
        lm = _layer_manifest(manifest, name, s, list(records.values()),
                             [t for t in todo if t not in records and t not in skipped], created)  # fmt: skip
        for e in exts:
            if any(e.name in t.keypoints for t in lm.tiles):
                lm.features[e.name] = features_summary(lm, e)
        lf.save(lm)

    try:
        save()
        for tid in todo:
            base = manifest.tile(tid)
            rgb, valid, owner = composite_tile(base, plan[tid], cache)
            coverage = float(valid.mean())
            if coverage < MIN_TILE_COVERAGE:
                skipped.add(tid)
                save()
                if bar is not None:
                    bar.update(1)
                continue
            base_rgb, base_valid = read_tile_image(folder, base)
            stale, covered = stale_share(rgb, valid, base_rgb, base_valid)
            rec = TileRecord(id=tid, file=base.file, row=base.row, col=base.col, width=base.width,
                             height=base.height, transform=base.transform, corners=dict(base.corners),
                             valid_fraction=round(coverage, 6), sha256="", crs=manifest.crs)  # fmt: skip
            write_tile_tiff(lf.tile_path(rec), np.moveaxis(rgb, -1, 0), valid, base.affine, manifest.crs,
                            description=f"wildnav map tile {tid}, layer {name}",
                            copyright="the flight's own photos")  # fmt: skip
            rec.sha256 = sha256_file(lf.tile_path(rec))
            filled = rgb.copy()
            filled[~valid] = rgb[valid].mean(axis=0).astype(np.uint8) if valid.any() else 0
            kp_mask = cv2.erode(valid.astype(np.uint8), np.ones((2 * KEYPOINT_MARGIN_PX + 1,) * 2, np.uint8)) > 0
            for e in exts:
                write_tile_features(lf, rec, e, image=filled, mask=kp_mask)
            used = sorted({plan[tid][i][0].filename for i in np.unique(owner[owner >= 0])})
            confs_used = [f.confidence for f, _ in plan[tid] if f.filename in used]
            sigmas = [f.sigma_m for f, _ in plan[tid] if f.filename in used and f.sigma_m is not None]
            quality[tid] = {"photos": len(used), "photo_files": used, "coverage": round(coverage, 4),
                            "stale": round(stale, 4), "compared": round(covered, 4),
                            "min_confidence": round(min(confs_used), 4) if confs_used else None,
                            "max_sigma_m": round(max(sigmas), 3) if sigmas else None}  # fmt: skip
            records[tid] = rec
            report.written.append(tid)
            save()
            if bar is not None:
                bar.update(1)
                bar.set_postfix(stale=f"{stale:.2f}", refresh=False)
    finally:
        if bar is not None:
            bar.close()
    lm = lf.load()
    for c in confs:  # the layer's tile index, where the map has one for this conf
        if index_paths(folder, c)[0].is_file() and lm.tiles:
            chash = str(manifest.features.get(c, {}).get("config_hash", ""))
            build_index(lf, lm, c, chash)
    rec = LayerRecord(
        name=name, path=f"{LAYERS_DIR}/{name}", created=created, captured=captured, tiles=sorted(records),
        flight=settings["flight"] | {"photos_refused": len(refused)}, thresholds=cfg.to_json(),
        quality={k: quality[k] for k in sorted(records)}, refused=dict(sorted(refused.items())), features=confs,
        tool_version=f"tilegen {tilegen.__version__}",
    )  # fmt: skip
    manifest = folder.load()  # the map's manifest as it is now; only its layers list and time change
    manifest.layers = [d for d in manifest.layers if d.get("name") != name] + [rec.to_json()]
    manifest.updated = _now()
    folder.save(manifest)
    report.quality = rec.quality
    report.seconds = time.perf_counter() - t0
    return report


def _photo_size(path: Path) -> tuple[int, int]:
    """(width, height) of the photo as decoded: the pixels its homography describes."""
    img, _ = load_photo(path)
    return img.shape[1], img.shape[0]
