"""Localize one drone photo against a map folder's cached tile features.

Per photo (:meth:`Localizer.localize`):

1. Views: the photo is rotated north-up with its heading (or, without a heading, at every
   ``rotation_step_deg``) and scaled so that one working pixel covers one map pixel on the ground (from the
   altitude and focal length; else a few scales as fractions of the tile size).
2. Features of each view are extracted ONCE with the map's extractor.
3. Candidate tiles (all tiles, or those whose footprint meets the ``prior`` disc) are ranked from the
   cached descriptors (:func:`wildnav.ranking.rank_tiles`); the full matcher runs on the best few only.
4. A homography (``cv2.USAC_MAGSAC``) per pair; the acceptance checks of :mod:`wildnav.acceptance`; the
   best accepted hypothesis is compared with the best disagreeing one.
5. The position is the ground point under the camera: :func:`wildnav.camera.nadir_pixel` (pitch/roll
   corrected) mapped through the homography, the tile's affine transform and its CRS (pyproj).
6. A calibrated confidence (:mod:`wildnav.confidence`); below ``min_confidence`` the status is
   ``no_fix:low_confidence`` and the best guess is kept in the result.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

# OpenMP threads that sleep instead of spinning while they wait: on a shared or loaded CPU, spinning made every
# torch call (ALIKED, LightGlue) take 2-3x the CPU time and wall time (bench/RESULTS.md "localize"). Only
# effective when set before torch is first imported; an explicit OMP_WAIT_POLICY in the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from wildnav.acceptance import AcceptanceConfig, check_geometry, footprint_scale, project
from wildnav.camera import CameraModel, CameraPose, footprint, nadir_pixel
from wildnav.confidence import confidence, confidence_features, model_for
from wildnav.errors import ImageReadError, InvalidInputError, MapFormatError
from wildnav.features.base import Features
from wildnav.geo import GEOD, from_lonlat, map_to_pixel, pixel_to_lonlat
from wildnav.mapfolder import MapFolder, MapManifest, TileRecord, open_map
from wildnav.metadata import PhotoMetadata
from wildnav.photos import load_photo
from wildnav.pose import focal_from_homography, pose_from_homography
from wildnav.ranking import DescriptorIndex, TileScore, coarse_windows, rank_tiles

log = logging.getLogger(__name__)

FIX = "fix"
# Ranking similarity floor per extractor model (``rank_min_similarity=None``). Measured on the 40-tile bench
# map (bench/RESULTS.md "localize"): with ALIKED at 0.5 unrelated tiles score ~70 % of the true tile (chance
# mutual neighbours) and the true tile came 3rd; at 0.7 the true tile is first on every photo and unrelated
# tiles score ~0-15 %, which is what lets the early stop skip LightGlue on them.
RANK_MIN_SIMILARITY = {"aliked": 0.7}
DEFAULT_RANK_MIN_SIMILARITY = 0.5


@dataclass(frozen=True)
class Prior:
    """A search region: only tiles whose footprint meets this disc are ranked."""

    latitude: float
    longitude: float
    radius_m: float
    # the track's predicted position (lat, lon) and its 1-sigma (m), when a flight track gives one: a fix that
    # lands inside its gate needs no competing tile verified (LocalizerConfig.early_stop_track_sigmas)
    predicted: tuple[float, float, float] | None = None

    @classmethod
    def parse(cls, text: str) -> Prior:
        """``"LAT,LON,RADIUS_M"``."""
        parts = [p for p in text.replace(",", " ").split() if p]
        try:
            lat, lon, radius = (float(p) for p in parts)
        except ValueError:
            raise InvalidInputError(f"prior must be LAT,LON,RADIUS_M (3 numbers), got {text!r}") from None
        if not (-90 <= lat <= 90 and -180 <= lon <= 180) or not radius > 0:
            raise InvalidInputError(f"prior out of range (lat in [-90,90], lon in [-180,180], radius > 0): {text!r}")
        return cls(lat, lon, radius)


@dataclass
class LocalizerConfig:
    """Tunable parameters of the localizer (all documented in the README)."""

    top_k: int = 3  # tiles passed to the full matcher (per photo; a rotation search adds a few)
    rank_tile_keypoints: int = 512  # strongest cached descriptors per tile used for ranking
    rank_photo_keypoints: int = 1024
    rank_min_similarity: float | None = None  # mutual-NN similarity floor for ranking (None: per extractor)
    rank_low_similarity: float = 0.5  # weak mutual neighbours also count, x rank_low_weight (ranking.rank_tiles)
    rank_low_weight: float = 0.3
    rank_fallback_ratio: float | None = 0.9  # when no tile passes the floors: Lowe-ratio mutual neighbours (None: off)
    window_min_similarity: float = 0.5  # ... for the coarse window of the full matcher
    coarse_window: bool = True  # full matcher only on the tile keypoints near the photo (ranking.coarse_windows)
    coarse_window_min_keypoints: int = 600  # ... for tiles with more cached keypoints than this
    match_tile_keypoints: int = 1024  # cap on the tile keypoints given to the full matcher (strongest first; 0: all)
    photo_window: bool = True  # ... and only the photo keypoints the coarse window maps onto the tile
    match_photo_keypoints: int = 0  # cap on the photo keypoints given to the full matcher (strongest first; 0: all)
    gsd_factor: float = 1.0  # working photo GSD = tile-feature GSD x gsd_factor (see Localizer.feature_gsd_m)
    max_work_side: int = 1024  # cap on the working photo's long side (px)
    max_work_pixels: int = 160_000  # cap on the rotated working canvas (px, black corners included; 0: none)
    unknown_scale_fractions: tuple[float, ...] = (0.35, 0.7)  # working long side / tile long side
    rotation_step_deg: float = 45.0  # rotation search step when the heading is unknown
    ransac_px: float = 4.0
    ransac_iterations: int = 2000
    border_px: int = 4  # drop keypoints this close to the rotated photo's border
    min_confidence: float = 0.5
    fast_verify: bool = True  # try a homography on the coarse window's mutual neighbours before the full matcher
    fast_min_inliers: int = 60  # ... accepted (no full matcher) only with this many inliers and every check passed
    early_stop: bool = True  # stop verifying once the best-ranked hypotheses settle it (Localizer._skippable)
    early_stop_rank_ratio: float = 0.5  # skip a tile ranked below this x the accepted tile's score (see docs)
    early_stop_track_sigmas: float = 3.0  # ... skip all once a fix lies this many sigmas from the track's prediction
    early_stop_track_max_m: float = 25.0  # ... and at most this far from it (0: never stop on the track)
    warm_up: bool = True  # run the extractor and matcher once at construction (first calls are slow)
    pose_from_homography: bool = True  # ground point under the camera from the homography (needs the focal length)
    pose_max_tilt_deg: float = 20.0  # ... used only when the recovered tilt from nadir is at most this
    pose_height_ratio: tuple[float, float] = (0.6, 1.6)  # ... and its height / the recorded altitude lies in this
    pose_min_shift_deg: float = 0.5  # ... and it moves the nadir by more than height x tan(this) (else: recorded)
    pose_min_sigmas: float = 3.0  # ... and by more than this many of its own sigmas (half-sampled inliers)
    pose_bootstrap: int = 8  # half-samples for that sigma (0: no such test)
    # photos that record no attitude (PhotoMetadata.attitude_recorded): the tilt is an uncertainty, not zero
    assumed_tilt_deg: float = 5.0  # 1-sigma tilt from nadir of such a camera (docs "wildnav run": why 5)
    pose_max_tilt_unknown_deg: float = 45.0  # pose_max_tilt_deg for them (an oblique photo is not implausible)
    self_calibrate: bool = True  # no focal length: estimate it from the homography (pose.focal_from_homography)
    # relative 1-sigma of the focal length the pose uses, recorded / self-calibrated: the pose's nadir moves by
    # about that share of its offset from the principal point's ground point (h x tan(tilt)); see bench "real"
    pose_focal_rel_sigma: tuple[float, float] = (0.05, 0.1)
    assumed_hfov_deg: float = 70.0  # horizontal field of view assumed to guess the height when nothing gives it
    acceptance: AcceptanceConfig = field(default_factory=AcceptanceConfig)

    @classmethod
    def from_kwargs(cls, **conf: Any) -> LocalizerConfig:
        known = {f.name for f in fields(cls)}
        acc_known = {f.name for f in fields(AcceptanceConfig)}
        acc = {k: conf.pop(k) for k in list(conf) if k in acc_known}
        unknown = set(conf) - known
        if unknown:
            raise InvalidInputError(f"unknown localizer option(s): {sorted(unknown)}")
        cfg = cls(**conf)
        if acc:
            cfg = replace(cfg, acceptance=replace(cfg.acceptance, **acc))
        return cfg


@dataclass
class MatchDetail:
    """What a hypothesis looked like, for plots: inliers and the photo footprint in tile pixels."""

    tile: str
    photo_points: np.ndarray  # (M, 2) inlier points in ORIGINAL photo pixels
    tile_points: np.ndarray  # (M, 2) inlier points in tile pixels
    footprint_tile_px: np.ndarray  # (4, 2) photo corners TL, TR, BR, BL projected into the tile
    nadir_tile_px: tuple[float, float]
    rotation_deg: float
    work_px_tile_px: float = float("nan")  # tile pixels per working-photo pixel (the homography's mean scale)
    nadir_sigma_px: float = 0.0  # 1-sigma of the homography pose's nadir when it placed the fix (tile px)


@dataclass
class LocalizationResult:
    """The answer for one photo. ``latitude``/``longitude`` are set only for a fix; the best guess always."""

    filename: str
    status: str
    latitude: float | None = None
    longitude: float | None = None
    heading_deg: float | None = None
    confidence: float = 0.0
    inliers: int = 0
    tile: str | None = None
    time_s: float = 0.0
    guess_latitude: float | None = None
    guess_longitude: float | None = None
    matches: int = 0
    inlier_ratio: float = 0.0
    second_ratio: float = 0.0
    scale_error: float = float("nan")
    rank_score: float = 0.0
    message: str = ""
    true_latitude: float | None = None
    true_longitude: float | None = None
    error_m: float | None = None  # fix to truth (set when truth is known and there is a fix)
    guess_error_m: float | None = None  # best guess to truth, also for a no_fix
    footprint_lonlat: list[tuple[float, float]] | None = None
    detail: MatchDetail | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def is_fix(self) -> bool:
        return self.status == FIX

    @property
    def reason(self) -> str | None:
        return None if self.is_fix else self.status.split(":", 1)[-1]


@dataclass
class View:
    """The photo rotated north-up and scaled: ``affine`` maps original photo pixels to working pixels."""

    rotation_deg: float
    scale: float
    affine: np.ndarray  # 3x3
    image: np.ndarray
    valid: np.ndarray  # uint8 mask of pixels that come from the photo
    expected_scale: float  # expected tile px per working px
    scale_known: bool
    original_size: tuple[int, int] = (0, 0)  # (width, height) of the photo before rotation/scaling
    features: Features | None = None


@dataclass
class Hypothesis:
    view: View
    tile: TileRecord
    rank_score: float
    matches: int = 0
    inliers: int = 0
    h: np.ndarray | None = None  # working px -> tile px
    inlier_mask: np.ndarray | None = None
    pts_work: np.ndarray | None = None
    pts_tile: np.ndarray | None = None
    nadir_tile_px: tuple[float, float] | None = None
    nadir_sigma_px: float = 0.0  # 1-sigma of the pose's nadir when the homography pose placed it (tile px)
    lonlat: tuple[float, float] | None = None
    heading_deg: float | None = None
    reason: str | None = "few_matches"
    method: str | None = None  # "fast": the coarse window's mutual neighbours; "full": the full matcher


def make_view(
    image: np.ndarray,
    rotation_deg: float,
    scale: float,
    *,
    expected_scale: float = 1.0,
    scale_known: bool = True,
) -> View:
    """Rotate ``image`` clockwise by ``rotation_deg`` (puts north up for heading = rotation) and scale it."""
    h0, w0 = image.shape[:2]
    small = cv2.resize(image, (max(8, round(w0 * scale)), max(8, round(h0 * scale))), interpolation=cv2.INTER_AREA)
    sx, sy = small.shape[1] / w0, small.shape[0] / h0
    t = math.radians(rotation_deg)
    c, s = math.cos(t), math.sin(t)
    rot = np.array([[c, -s], [s, c]])  # clockwise on screen (image y points down)
    w1, h1 = small.shape[1], small.shape[0]
    corners = np.array([[0, 0], [w1, 0], [w1, h1], [0, h1]], float) @ rot.T
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    out_w, out_h = math.ceil(hi[0] - lo[0] - 1e-6), math.ceil(hi[1] - lo[1] - 1e-6)
    m_rot = np.eye(3)
    m_rot[:2, :2] = rot
    m_rot[:2, 2] = -lo
    m_scale = np.diag([sx, sy, 1.0])
    if abs(rotation_deg % 360.0) < 1e-9:
        work, valid = small, np.full(small.shape[:2], 255, np.uint8)
    else:
        # m_rot works in the corner-origin frame of the keypoints (pixel i spans [i, i+1)); OpenCV's warps
        # address pixel centres at integers: conjugate by the half-pixel shift, else the view is off by up to
        # 0.7 working px (0.3 m at 0.4 m/px), a bias no per-fix sigma explains
        half = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
        m_cv = (np.linalg.inv(half) @ m_rot @ half)[:2]
        work = cv2.warpAffine(small, m_cv, (out_w, out_h), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
        valid = cv2.warpAffine(np.full(small.shape[:2], 255, np.uint8), m_cv, (out_w, out_h), flags=cv2.INTER_NEAREST)
    return View(
        rotation_deg, scale, m_rot @ m_scale, np.ascontiguousarray(work), valid, expected_scale, scale_known, (w0, h0)
    )


def _canvas_scale_cap(width: int, height: int, rotation_deg: float, max_pixels: int) -> float:
    """The largest scale at which a ``width`` x ``height`` photo rotated by ``rotation_deg`` fits a canvas of
    ``max_pixels`` (the extractor's cost grows with the canvas, black corners included); inf when no cap."""
    if max_pixels <= 0:
        return math.inf
    t = math.radians(rotation_deg)
    c, s = abs(math.cos(t)), abs(math.sin(t))
    return math.sqrt(max_pixels / ((width * c + height * s) * (width * s + height * c)))


def _strongest(index: np.ndarray | None, n: int, cap: int) -> np.ndarray | None:
    """The first ``cap`` of ``index`` (all ``n`` when None): features are score-sorted, so the strongest ones;
    ``index`` itself when it is within the cap (``cap`` 0: no cap)."""
    if not cap or (n if index is None else len(index)) <= cap:
        return index
    return (np.arange(n) if index is None else index)[:cap]


def _filter_border(features: Features, valid: np.ndarray, border_px: int) -> Features:
    if len(features) == 0:
        return features
    mask = valid
    if border_px > 0:
        mask = cv2.erode(valid, np.ones((2 * border_px + 1, 2 * border_px + 1), np.uint8))
    # pixels on the outer edge of the canvas are border too
    mask = mask.copy()
    if border_px > 0:
        mask[:border_px], mask[-border_px:], mask[:, :border_px], mask[:, -border_px:] = 0, 0, 0, 0
    xy = np.floor(features.keypoints).astype(int)
    xy[:, 0] = np.clip(xy[:, 0], 0, mask.shape[1] - 1)
    xy[:, 1] = np.clip(xy[:, 1], 0, mask.shape[0] - 1)
    keep = mask[xy[:, 1], xy[:, 0]] > 0
    if keep.all():
        return features
    return features.subset(keep)


def load_extractor(name: str, device: str = "cpu") -> Any:
    """The shared extractor from :mod:`wildnav.features` (loaded once per process)."""
    from wildnav.features import get_extractor

    return get_extractor(name, device=device)


def load_tile_features(folder: MapFolder, manifest: MapManifest, extractor: Any) -> dict[str, Features]:
    """All tiles' cached features (validated); a missing cache set is one clear error naming the fix."""
    from wildnav.features.cache import load_map_features, recompute_hint

    if not folder.is_dir(folder.features_dir(extractor.name)):
        raise MapFormatError(
            f"map {folder.root} has no feature caches for extractor {extractor.name!r}; compute them with "
            f"{recompute_hint(folder, extractor.name, overwrite=False)}"
        )
    return load_map_features(folder, manifest, extractor)


class Localizer:
    """Localize photos against one map folder with one extractor (loaded once)."""

    def __init__(
        self,
        map_dir: str | Path,
        extractor: str | Any = "aliked",
        device: str = "cpu",
        *,
        tile_features: dict[str, Features] | None = None,
        photo_extractor: Any = None,
        **conf: Any,
    ) -> None:
        """``photo_extractor`` (default: ``extractor``) describes the photos: the base configuration of a pyramid
        level (``wildnav.levels``), whose smaller ``max_side`` must not shrink the pre-scaled working photo."""
        self.folder = open_map(map_dir)
        self.manifest = self.folder.load()
        if not self.manifest.tiles:
            raise MapFormatError(f"map {map_dir} has no tiles")
        self.config = conf.pop("config", None) or LocalizerConfig.from_kwargs(**conf)
        self.extractor = load_extractor(extractor, device) if isinstance(extractor, str) else extractor
        self.matcher = self.extractor.matcher()
        self.photo_extractor = photo_extractor or self.extractor
        t0 = time.perf_counter()
        given = tile_features is not None
        self.tile_features = tile_features if given else load_tile_features(self.folder, self.manifest, self.extractor)
        self.tiles = {t.id: t for t in self.manifest.tiles if t.id in self.tile_features}
        self._index: DescriptorIndex | None = None
        if not given:  # features given by the caller (possibly lazy): build the dense index on first use
            _ = self.index
        self.load_time_s = time.perf_counter() - t0
        self.rotation_invariant = bool(getattr(self.extractor, "conf", {}).get("rotation_invariant", False)) or str(
            self.extractor.name
        ).startswith("sift")
        self.matcher_type = str(getattr(self.extractor, "conf", {}).get("matcher", {}).get("type", "lightglue"))
        self.ranker: Callable[[Features, Sequence[str]], list[TileScore]] = self._rank
        model = str(getattr(self.extractor, "conf", {}).get("model", self.extractor.name))
        self.rank_min_similarity = (
            self.config.rank_min_similarity
            if self.config.rank_min_similarity is not None
            else RANK_MIN_SIMILARITY.get(model, DEFAULT_RANK_MIN_SIMILARITY)
        )
        if self.config.warm_up:
            self.warm_up()
        log.info("map %s: %d tiles, caches loaded in %.2f s", map_dir, len(self.tiles), self.load_time_s)

    def warm_up(self) -> None:
        """Run the extractor and the matcher once on a small textured image: the first calls of a torch model
        allocate and pick kernels (seconds), which must not land on the first photo of a flight."""
        rng = np.random.default_rng(0)
        img = cv2.GaussianBlur(rng.integers(0, 256, (256, 256, 3), dtype=np.uint8), (3, 3), 0)
        try:
            f = self.photo_extractor.extract(img)
            if len(f) >= 4:
                self.matcher.match(f, f)
        except Exception as exc:  # warm-up is an optimisation only; a real problem shows on the first photo
            log.debug("warm-up failed: %s", exc)

    @property
    def index(self) -> DescriptorIndex:
        """The dense descriptor stack used by the default ranker (built once)."""
        if self._index is None:
            feats = {tid: self.tile_features[tid] for tid in self.tiles}
            self._index = DescriptorIndex(feats, max_keypoints=self.config.rank_tile_keypoints)
        return self._index

    @property
    def feature_gsd_m(self) -> float:
        """Ground size of one pixel of the image the tile features were detected in (metres).

        The extractor resizes a tile whose long side exceeds its ``max_side`` (ALIKED: 1400 px -> 1024 px), so
        the photo is scaled to that coarser GSD: same scale on both sides, and a smaller photo to process.
        """
        max_side = int(getattr(self.extractor, "conf", {}).get("max_side", 0) or 0)
        long_tile = max(self.manifest.tile_width, self.manifest.tile_height)
        factor = long_tile / max_side if 0 < max_side < long_tile else 1.0
        return self.manifest.gsd_m * factor

    # -- candidate tiles -------------------------------------------------------------------------------------
    def candidate_tiles(self, prior: Prior | None = None) -> list[str]:
        """All tile ids, or those whose footprint intersects the prior disc."""
        ids = list(self.tiles)
        if prior is None:
            return ids
        crs = self.manifest.crs
        cx, cy = from_lonlat(crs, prior.longitude, prior.latitude)
        az = np.linspace(0, 360, 24, endpoint=False)
        lons, lats, _ = GEOD.fwd(
            np.full(24, prior.longitude), np.full(24, prior.latitude), az, np.full(24, prior.radius_m)
        )
        px, py = from_lonlat(crs, lons, lats)
        radius = float(np.max(np.hypot(px - cx, py - cy)))
        out = []
        for tid in ids:
            left, bottom, right, top = self.tiles[tid].bounds()
            dx = max(left - cx, 0.0, cx - right)
            dy = max(bottom - cy, 0.0, cy - top)
            if math.hypot(dx, dy) <= radius:
                out.append(tid)
        return out

    def _rank(self, photo: Features, candidates: Sequence[str]) -> list[TileScore]:
        return rank_tiles(
            photo,
            candidates,
            self.index,
            max_photo_keypoints=self.config.rank_photo_keypoints,
            min_similarity=self.rank_min_similarity,
            low_similarity=self.config.rank_low_similarity,
            low_weight=self.config.rank_low_weight,
            fallback_ratio=self.config.rank_fallback_ratio,
        )

    # -- views -----------------------------------------------------------------------------------------------
    def plan_views(self, image: np.ndarray, meta: PhotoMetadata | None) -> list[View]:
        """The rotated, scaled versions of ``image`` to extract features from."""
        cfg = self.config
        h0, w0 = image.shape[:2]
        heading = meta.heading_deg if meta is not None else None
        if heading is not None:
            rotations = [heading]
        elif self.rotation_invariant:
            rotations = [0.0]
        else:
            step = max(cfg.rotation_step_deg, 1.0)
            rotations = [float(r) for r in np.arange(0.0, 360.0 - 1e-9, step)]
        map_gsd = self.feature_gsd_m
        tile_px_per_feature_px = map_gsd / self.manifest.gsd_m  # tile keypoints are in full tile pixels
        scales: list[tuple[float, float, bool]] = []  # (scale, expected tile px per work px, known)
        ground_gsd = self.ground_gsd_m(w0, h0, meta)
        if ground_gsd is not None:
            s = ground_gsd / (map_gsd * cfg.gsd_factor)
            s_used = min(s, cfg.max_work_side / max(w0, h0))
            scales.append((s_used, tile_px_per_feature_px * cfg.gsd_factor * s / s_used, True))
        else:
            long_tile = max(self.manifest.tile_width, self.manifest.tile_height)
            for frac in cfg.unknown_scale_fractions:
                s = min(frac * long_tile / tile_px_per_feature_px, cfg.max_work_side) / max(w0, h0)
                scales.append((s, tile_px_per_feature_px, False))
        views = []
        for rot in rotations:
            for s, exp, known in scales:
                s_used = min(s, _canvas_scale_cap(w0, h0, rot, cfg.max_work_pixels))
                views.append(make_view(image, rot, s_used, expected_scale=exp * s / s_used, scale_known=known))
        return views

    def ground_gsd_m(self, w0: int, h0: int, meta: PhotoMetadata | None) -> float | None:
        """Mean ground metres per pixel of a ``w0`` x ``h0`` photo (its footprint over its pixels, with the
        recorded attitude), or None without a focal length and an altitude."""
        cam = self._camera(meta, w0, h0)
        alt = meta.altitude_m if meta is not None else None
        if cam is None or alt is None or meta is None:
            return None
        fp = footprint(cam, CameraPose(0.0, 0.0, alt, 0.0, meta.camera_pitch_deg, meta.camera_roll_deg))
        if not np.all(np.isfinite(fp)):
            return cam.nadir_gsd_m(alt)
        area = 0.5 * abs(np.dot(fp[:, 0], np.roll(fp[:, 1], -1)) - np.dot(fp[:, 1], np.roll(fp[:, 0], -1)))
        return math.sqrt(area / (w0 * h0))

    @staticmethod
    def _camera(meta: PhotoMetadata | None, w0: int, h0: int) -> CameraModel | None:
        if meta is None:
            return None
        cam = meta.camera()
        if cam is None:
            return None
        if (cam.width, cam.height) != (w0, h0):  # metadata of another size than the pixels given
            cam = cam.scaled(w0 / cam.width)
        return cam

    def extract_view(self, view: View) -> Features:
        """Features of a view; keypoints near the rotated photo's border are dropped."""
        mask = None if view.valid.all() else view.valid > 0
        feats = self.photo_extractor.extract(view.image, mask=mask)
        view.features = _filter_border(feats, view.valid, self.config.border_px)
        return view.features

    # -- one hypothesis --------------------------------------------------------------------------------------
    def verify(
        self,
        view: View,
        tile: TileRecord,
        rank_score: float,
        nadir_orig: tuple[float, float],
        *,
        camera: CameraModel | None = None,
        altitude_m: float | None = None,
        attitude_known: bool = True,
    ) -> Hypothesis:
        """Full matcher + robust homography between a view and a tile; position and acceptance checks.

        With ``camera`` (intrinsics of the original photo), the ground point under the camera comes from the
        homography's camera pose (:func:`wildnav.pose.pose_from_homography`) when that pose is plausible, so a
        tilt the metadata does not record does not move the fix; else from ``nadir_orig`` (recorded attitude).
        Without ``attitude_known`` the tilt is an uncertainty (:meth:`_nadir_from_pose`).
        """
        hyp = Hypothesis(view, tile, rank_score)
        f0 = view.features
        f1 = self.tile_features[tile.id]
        if f0 is None or len(f0) < 4 or len(f1) < 4:
            return hyp
        sub = None
        photo_sub = None
        window = self.config.coarse_window and len(f1) > self.config.coarse_window_min_keypoints
        both = None
        if window or self.config.fast_verify:
            both = coarse_windows(
                f0,
                f1,
                max_photo_keypoints=self.config.rank_photo_keypoints,
                min_similarity=self.config.window_min_similarity,
            )
        if both is not None and self.config.fast_verify and len(both.photo_idx) >= self.config.fast_min_inliers:
            fast = self._fit(
                Hypothesis(view, tile, rank_score), view, tile, f0.keypoints[both.photo_idx],
                f1.keypoints[both.tile_idx], nadir_orig, camera, altitude_m, attitude_known,
            )
            if fast.reason is None and fast.inliers >= self.config.fast_min_inliers:
                fast.method = "fast"
                return fast
        if both is not None and window:
            if not both.tile_keep.all():
                sub = np.flatnonzero(both.tile_keep)
            if self.config.photo_window and not both.photo_keep.all():
                photo_sub = np.flatnonzero(both.photo_keep)
        sub = _strongest(sub, len(f1), self.config.match_tile_keypoints)
        photo_sub = _strongest(photo_sub, len(f0), self.config.match_photo_keypoints)
        if sub is not None:
            f1 = f1.subset(sub)
        if photo_sub is not None:
            f0 = f0.subset(photo_sub)
        m = self.matcher.match(f0, f1)
        hyp.method = "full"
        return self._fit(
            hyp, view, tile, f0.keypoints[m.indices[:, 0]], f1.keypoints[m.indices[:, 1]], nadir_orig, camera,
            altitude_m, attitude_known,
        )

    def _fit(
        self,
        hyp: Hypothesis,
        view: View,
        tile: TileRecord,
        p0: np.ndarray,
        p1: np.ndarray,
        nadir_orig: tuple[float, float],
        camera: CameraModel | None,
        altitude_m: float | None,
        attitude_known: bool = True,
    ) -> Hypothesis:
        """Robust homography on tentative matches ``p0`` (working px) -> ``p1`` (tile px), position, checks."""
        hyp.matches = len(p0)
        if len(p0) < 4:
            return hyp
        p0 = np.asarray(p0, np.float64)
        p1 = np.asarray(p1, np.float64)
        h, mask = cv2.findHomography(
            p0, p1, cv2.USAC_MAGSAC, self.config.ransac_px, maxIters=self.config.ransac_iterations, confidence=0.999
        )
        if h is None or mask is None:
            hyp.reason = "degenerate_homography"
            return hyp
        inl = mask.ravel().astype(bool)
        hyp.h, hyp.inlier_mask, hyp.inliers = h, inl, int(inl.sum())
        hyp.pts_work, hyp.pts_tile = p0, p1
        nadir_work = project(view.affine, np.array([nadir_orig]))[0]
        nt = project(h, np.array([nadir_work]))[0]
        h_orig = h @ view.affine
        focal_rel = self.config.pose_focal_rel_sigma[0]
        if camera is None and self.config.pose_from_homography and self.config.self_calibrate:
            camera = self._self_calibrated(h_orig, tile, view.original_size)
            focal_rel = self.config.pose_focal_rel_sigma[1]
        if camera is not None and self.config.pose_from_homography:
            inv = np.linalg.inv(view.affine)
            nt, hyp.nadir_sigma_px = self._nadir_from_pose(
                h_orig, tile, camera, altitude_m, fallback=nt,
                inliers=(project(inv, p0[inl]), p1[inl]), attitude_known=attitude_known, focal_rel_sigma=focal_rel,
            )
        elif not attitude_known:
            hyp.nadir_sigma_px = self._tilt_sigma_px(h_orig, view.original_size, camera, altitude_m)
        hyp.nadir_tile_px = (float(nt[0]), float(nt[1]))
        if np.all(np.isfinite(nt)):
            lon, lat = pixel_to_lonlat(tile.affine, self.manifest.crs, nt[0], nt[1])
            hyp.lonlat = (float(lon), float(lat))
            # heading: direction on the ground of the photo's "up" at the nadir pixel (both points through the
            # homography: the pose may have moved the fix, not the photo's axes)
            ends = project(h_orig, np.array([nadir_orig, [nadir_orig[0], nadir_orig[1] - 0.1 * view.original_size[1]]]))
            if np.all(np.isfinite(ends)):
                lon0, lat0 = pixel_to_lonlat(tile.affine, self.manifest.crs, ends[:, 0], ends[:, 1])
                az, _, _ = GEOD.inv(float(lon0[0]), float(lat0[0]), float(lon0[1]), float(lat0[1]))
                hyp.heading_deg = float(az % 360.0)
        work_h, work_w = view.image.shape[:2]
        hyp.reason = check_geometry(
            self.config.acceptance,
            inliers=hyp.inliers,
            matches=hyp.matches,
            h=h,
            work_size=(work_w, work_h),
            expected_scale=view.expected_scale,
            scale_known=view.scale_known,
            nadir_tile_px=hyp.nadir_tile_px,
            tile_size=(tile.width, tile.height),
        )
        return hyp

    def _nadir_from_pose(
        self,
        h_orig_to_tile: np.ndarray,
        tile: TileRecord,
        camera: CameraModel,
        altitude_m: float | None,
        *,
        fallback: np.ndarray,
        inliers: tuple[np.ndarray, np.ndarray] | None = None,
        attitude_known: bool = True,
        focal_rel_sigma: float = 0.0,
    ) -> tuple[np.ndarray, float]:
        """Tile pixel under the camera from the homography's pose, and that pose's nadir 1-sigma (tile px; NaN
        when not measured); ``(fallback, 0)`` when the pose is implausible, or when it agrees with ``fallback``
        (the recorded attitude) within the pose's own noise.

        That noise is measured by half-sampling ``inliers`` (original photo px, tile px): the homography is
        refitted on ``pose_bootstrap`` random halves, and the RMS distance of their nadirs from the full one is
        the nadir's 1-sigma (a half-sample estimate deviates from the full one by about the full one's own
        error). The pose is used only when it moves the nadir by more than ``pose_min_sigmas`` x that sigma
        and by more than height x tan(``pose_min_shift_deg``).

        Where the photo records no attitude (``attitude_known`` False), ``fallback`` (the camera assumed
        straight down) has a 1-sigma of height x tan(``assumed_tilt_deg``): the two estimates are fused by
        inverse variance, and the fused 1-sigma is returned, unless they disagree by more than 3 combined sigmas
        (an oblique camera: then the pose alone); without a plausible pose, ``fallback`` and that 1-sigma.

        A pose's 1-sigma also holds ``focal_rel_sigma`` x its nadir's distance from the ground point of the
        principal point (a focal length off by 5 % moves an oblique camera's nadir by ~5 % of h tan(tilt)).
        """
        t = tile.affine
        cx, cy = t.c + t.a * tile.width / 2.0, t.f + t.e * tile.height / 2.0  # local origin: the tile centre
        to_local = np.array([[t.a, t.b, t.c - cx], [t.d, t.e, t.f - cy], [0.0, 0.0, 1.0]])
        unit_m = self.manifest.gsd_m / math.hypot(t.a, t.d)  # metres per map unit along the ground

        max_tilt = self.config.pose_max_tilt_deg if attitude_known else self.config.pose_max_tilt_unknown_deg

        def nadir_of(h_local: np.ndarray) -> tuple[np.ndarray, Any] | None:
            pose = pose_from_homography(h_local, camera)
            if pose is None or pose.tilt_deg > max_tilt:
                return None
            if altitude_m:
                lo, hi = self.config.pose_height_ratio
                if not lo <= pose.height * unit_m / altitude_m <= hi:
                    return None
            px, py = map_to_pixel(t, pose.x + cx, pose.y + cy)
            return np.array([float(px), float(py)]), pose

        full = nadir_of(to_local @ h_orig_to_tile)
        principal = project(h_orig_to_tile, np.array([[camera.cx, camera.cy]]))[0]

        def with_focal_error(nadir: np.ndarray, sigma: float) -> float:
            return math.hypot(sigma, focal_rel_sigma * float(np.hypot(*(nadir - principal))))

        if not attitude_known:
            height_m = full[1].height * unit_m if full is not None else altitude_m
            tau = self._tilt_sigma_px(h_orig_to_tile, (camera.width, camera.height), camera, height_m)
            if full is None or not np.all(np.isfinite(fallback)):
                return (fallback, tau) if full is None else (full[0], tau)
            sigma = self._pose_nadir_sigma_px(inliers, to_local, nadir_of, full[0]) if inliers is not None else None
            if sigma is None or not math.isfinite(sigma) or self.config.pose_bootstrap <= 0:
                return fallback, tau
            sigma = with_focal_error(full[0], sigma)
            if float(np.hypot(*(full[0] - fallback))) > 3.0 * math.hypot(sigma, tau):
                return full[0], sigma  # an oblique camera: the straight-down assumption does not hold here
            wp, wf = 1.0 / max(sigma, 1e-6) ** 2, 1.0 / max(tau, 1e-6) ** 2
            return (wp * full[0] + wf * fallback) / (wp + wf), 1.0 / math.sqrt(wp + wf)
        if full is None:
            return fallback, 0.0
        nadir, pose = full

        def own_sigma() -> float | None:  # half-sampling costs 8 refits: only when the answer depends on it
            if inliers is None or self.config.pose_bootstrap <= 0:
                return float("nan")
            return self._pose_nadir_sigma_px(inliers, to_local, nadir_of, nadir)

        if not np.all(np.isfinite(fallback)):
            sigma = own_sigma()
            return nadir, float("nan") if sigma is None else with_focal_error(nadir, sigma)
        shift_px = float(np.hypot(*(nadir - fallback)))
        # where the recorded attitude agrees with the image (within the pose's own noise), keep it
        if shift_px * self.manifest.gsd_m <= pose.height * unit_m * math.tan(
            math.radians(self.config.pose_min_shift_deg)
        ):
            return fallback, 0.0
        sigma = own_sigma()
        if sigma is None or shift_px <= self.config.pose_min_sigmas * sigma:
            return fallback, 0.0
        return nadir, with_focal_error(nadir, sigma)

    def _pose_nadir_sigma_px(
        self,
        inliers: tuple[np.ndarray, np.ndarray],
        to_local: np.ndarray,
        nadir_of: Callable[[np.ndarray], tuple[np.ndarray, Any] | None],
        nadir: np.ndarray,
    ) -> float | None:
        """1-sigma (tile px) of the pose's nadir by half-sampling the inliers; None when it cannot tell."""
        src, dst = (np.asarray(a, np.float64) for a in inliers)
        n = len(src)
        if n < 16:
            return None
        rng = np.random.default_rng(n)  # deterministic per hypothesis
        dev = []
        for _ in range(self.config.pose_bootstrap):
            pick = rng.choice(n, n // 2, replace=False)
            h_b, _ = cv2.findHomography(src[pick], dst[pick], 0)
            got = nadir_of(to_local @ h_b) if h_b is not None else None
            if got is None:
                return None  # a half of the inliers already gives an implausible pose: not trustworthy
            dev.append(float(np.sum((got[0] - nadir) ** 2)))
        return math.sqrt(float(np.mean(dev)))

    def _self_calibrated(
        self, h_orig_to_tile: np.ndarray, tile: TileRecord, size: tuple[int, int]
    ) -> CameraModel | None:
        """The photo's camera with the focal length the homography implies (square pixels, centred principal
        point), or None where the view is too close to nadir to tell (then the tilt is small anyway)."""
        t = tile.affine
        to_map = np.array([[t.a, t.b, 0.0], [t.d, t.e, 0.0], [0.0, 0.0, 1.0]])  # metric, up to scale
        f = focal_from_homography(to_map @ h_orig_to_tile, *size)
        return None if f is None else CameraModel(size[0], size[1], f, f, size[0] / 2.0, size[1] / 2.0)

    def _tilt_sigma_px(
        self, h_orig_to_tile: np.ndarray, size: tuple[int, int], camera: CameraModel | None, height_m: float | None
    ) -> float:
        """1-sigma (tile px) of the nadir of a camera assumed straight down whose attitude is not recorded:
        height x tan(``assumed_tilt_deg``). The height is the recorded one, else the focal length x the ground
        size of a photo pixel, else the photo's ground width over 2 tan(``assumed_hfov_deg`` / 2)."""
        w, h = size
        centre = np.array([[w / 2.0, h / 2.0], [w / 2.0 + 1.0, h / 2.0], [w / 2.0, h / 2.0 + 1.0]])
        q = project(h_orig_to_tile, centre)
        px_m = math.sqrt(abs(float(np.cross(q[1] - q[0], q[2] - q[0])))) * self.manifest.gsd_m  # m per photo px
        if not height_m or not math.isfinite(height_m):
            if camera is not None:
                height_m = camera.fx * px_m
            else:
                height_m = w * px_m / (2.0 * math.tan(math.radians(self.config.assumed_hfov_deg) / 2.0))
        sigma_m = height_m * math.tan(math.radians(self.config.assumed_tilt_deg))
        return sigma_m / self.manifest.gsd_m if math.isfinite(sigma_m) else 0.0

    # -- one photo -------------------------------------------------------------------------------------------
    def localize(
        self,
        image_or_path: np.ndarray | str | Path,
        metadata: PhotoMetadata | None = None,
        prior: Prior | None = None,
        *,
        filename: str | None = None,
    ) -> LocalizationResult:
        """Localize one photo (an RGB array or a file). Never raises for a bad photo: returns a ``no_fix``."""
        t0 = time.perf_counter()
        name = filename or (Path(image_or_path).name if isinstance(image_or_path, (str, Path)) else "photo")
        try:
            if isinstance(image_or_path, (str, Path)):
                image, file_meta = load_photo(image_or_path, min_long_side=self.decode_long_side)
                metadata = metadata or file_meta
            else:
                image = np.asarray(image_or_path)
                if image.ndim == 2:
                    image = np.repeat(image[..., None], 3, axis=2)
                if image.ndim != 3 or image.shape[2] < 3 or image.dtype != np.uint8:
                    raise ImageReadError(f"expected an HxWx3 uint8 RGB image, got {image.shape} {image.dtype}")
                image = np.ascontiguousarray(image[..., :3])
        except ImageReadError as exc:
            return LocalizationResult(
                name, "no_fix:unreadable_image", message=str(exc), time_s=time.perf_counter() - t0
            )
        result = self._localize_image(image, metadata, prior, name)
        if metadata is not None and metadata.width and image.shape[1] != metadata.width:  # decoded at reduced size
            _to_photo_pixels(result, metadata.width / image.shape[1])
        result.time_s = time.perf_counter() - t0
        return result

    @property
    def decode_long_side(self) -> int:
        """The smallest long side a photo may be decoded at (JPEG DCT scaling): 1.5 x the longest working side
        the caps allow, so that the working image is still an area-averaged downscale."""
        side = float(self.config.max_work_side)
        if self.config.max_work_pixels > 0:
            side = min(side, math.sqrt(self.config.max_work_pixels * 16.0 / 9.0))  # widest common aspect, 0 deg
        return math.ceil(1.5 * side)

    def _localize_image(
        self, image: np.ndarray, meta: PhotoMetadata | None, prior: Prior | None, name: str
    ) -> LocalizationResult:
        cfg = self.config
        candidates = self.candidate_tiles(prior)
        if not candidates:
            return LocalizationResult(name, "no_fix:outside_map", message="the prior region does not meet the map")
        h0, w0 = image.shape[:2]
        cam = self._camera(meta, w0, h0)
        if cam is not None and meta is not None:
            try:
                nadir = nadir_pixel(cam, meta.camera_pitch_deg, meta.camera_roll_deg)
            except InvalidInputError as exc:
                return LocalizationResult(name, "no_fix:nadir_not_in_view", message=str(exc))
        else:
            nadir = (w0 / 2.0, h0 / 2.0)
        attitude_known = meta is not None and meta.attitude_recorded
        stages = {"views": 0.0, "extract": 0.0, "rank": 0.0, "verify": 0.0}  # wall s per stage
        t = time.perf_counter()
        views = self.plan_views(image, meta)
        stages["views"] = time.perf_counter() - t
        ranked: list[tuple[View, TileScore]] = []
        for view in views:
            t = time.perf_counter()
            feats = self.extract_view(view)
            stages["extract"] += time.perf_counter() - t
            if len(feats) < 4:
                continue
            t = time.perf_counter()
            ranked.extend((view, s) for s in self.ranker(feats, candidates))
            stages["rank"] += time.perf_counter() - t
        if not ranked:
            return LocalizationResult(name, "no_fix:few_features", message="no usable keypoints in the photo")
        ranked.sort(key=lambda vs: -vs[1].score)
        budget = cfg.top_k if len(views) == 1 else cfg.top_k + 1
        picked = [vs for vs in ranked if vs[1].score > 0][:budget]
        if not picked:
            return LocalizationResult(name, "no_fix:few_matches", message="no tile shares descriptors with the photo")
        hyps: list[Hypothesis] = []
        skipped: list[tuple[TileScore, float | None]] = []  # (tile, proxy second ratio; None: agrees)
        t = time.perf_counter()
        for i, (v, s) in enumerate(picked):
            hyps.append(
                self.verify(
                    v, self.tiles[s.tile], s.score, nadir, camera=cam, altitude_m=meta.altitude_m if meta else None,
                    attitude_known=attitude_known,
                )
            )
            if cfg.early_stop and (rest := self._skippable(hyps, picked[i + 1 :], prior)) is not None:
                skipped = rest
                break
        stages["verify"] = time.perf_counter() - t
        result = self._decide(name, hyps, skipped)
        result.extra["verified_tiles"] = len(hyps)
        result.extra["full_matcher_tiles"] = sum(h.method == "full" for h in hyps)
        result.extra["stage_s"] = stages
        return result

    def _skippable(
        self, hyps: list[Hypothesis], rest: Sequence[tuple[View, TileScore]], prior: Prior | None = None
    ) -> list[tuple[TileScore, float | None]] | None:
        """Whether the remaining candidates can be left unverified, given the hypotheses verified so far.

        Only after an accepted hypothesis ``A``, and only when every remaining tile is either (a) a tile whose
        footprint contains A's ground point (an overlapping tile shows the same ground: its hypothesis would
        agree, and agreeing hypotheses never enter the ambiguity check), or (b) ranked at most
        ``early_stop_rank_ratio`` x A's ranking score: it then counts in the ambiguity check and the confidence
        as a disagreeing hypothesis with ``rank score / A's rank score`` x A's inliers. That proxy is
        conservative: a tile sharing few descriptors with the photo gets far fewer LightGlue inliers still.
        Along a tracked flight (``prior.predicted``), every remaining tile is skipped as agreeing once A lies
        within ``early_stop_track_sigmas`` x the prediction's sigma (and ``early_stop_track_max_m``) of the
        predicted position: the track gate would accept A, and a wrong match landing there by chance is rare.
        Returns the skipped tiles with their proxy second ratio (``None`` for (a)), or ``None``: verify on.
        """
        accepted = [h for h in hyps if h.reason is None and h.lonlat is not None]
        if not accepted or not rest:
            return [] if accepted else None
        best = max(accepted, key=lambda h: (h.inliers, h.rank_score))
        if best.rank_score <= 0:
            return None
        if prior is not None and prior.predicted is not None and self.config.early_stop_track_max_m > 0:
            plat, plon, psigma = prior.predicted
            d = GEOD.inv(best.lonlat[0], best.lonlat[1], plon, plat)[2]
            if d <= min(self.config.early_stop_track_sigmas * psigma, self.config.early_stop_track_max_m):
                return [(s, None) for _, s in rest]
        x, y = from_lonlat(self.manifest.crs, best.lonlat[0], best.lonlat[1])
        out: list[tuple[TileScore, float | None]] = []
        for _, s in rest:
            left, bottom, right, top = self.tiles[s.tile].bounds()
            if left <= x <= right and bottom <= y <= top:
                out.append((s, None))
            elif s.score <= self.config.early_stop_rank_ratio * best.rank_score:
                out.append((s, s.score / best.rank_score))
            else:
                return None
        return out

    def _decide(
        self, name: str, hyps: list[Hypothesis], skipped: Sequence[tuple[TileScore, float | None]] = ()
    ) -> LocalizationResult:
        cfg = self.config
        accepted = [h for h in hyps if h.reason is None]
        pool = accepted or [h for h in hyps if h.lonlat is not None] or hyps
        best = max(pool, key=lambda h: (h.inliers, h.rank_score))
        second: float = 0
        if best.lonlat is not None and best.reason is None:  # unverified tiles (early stop): conservative proxy
            for _, proxy in skipped:
                if proxy is not None:
                    second = max(second, proxy * best.inliers)
        if best.lonlat is not None:
            for h in hyps:
                if h is best or h.lonlat is None or h.reason == "degenerate_homography":
                    continue
                d = GEOD.inv(best.lonlat[0], best.lonlat[1], h.lonlat[0], h.lonlat[1])[2]
                if d > cfg.acceptance.agree_m:
                    second = max(second, h.inliers)
        second_ratio = second / best.inliers if best.inliers else 0.0
        scale_err = float("nan")
        if best.h is not None:
            hh, ww = best.view.image.shape[:2]
            scale_err = footprint_scale(best.h, ww, hh) / best.view.expected_scale
        ratio = best.inliers / best.matches if best.matches else 0.0
        coefs, intercept = model_for(self.matcher_type)
        feats = confidence_features(best.inliers, ratio, second_ratio, scale_err)
        conf = confidence(feats, coefs, intercept)
        reason = best.reason
        if reason is None and second_ratio > cfg.acceptance.max_second_ratio:
            reason = "ambiguous"
        if reason is not None:
            conf = min(conf, 0.0 if reason in ("few_matches", "degenerate_homography") else conf)
        if reason is None and conf < cfg.min_confidence:
            reason = "low_confidence"
        res = LocalizationResult(
            name,
            FIX if reason is None else f"no_fix:{reason}",
            confidence=round(conf, 4),
            inliers=best.inliers,
            tile=best.tile.id,
            matches=best.matches,
            inlier_ratio=ratio,
            second_ratio=second_ratio,
            scale_error=scale_err,
            rank_score=best.rank_score,
        )
        if best.lonlat is not None:
            res.guess_longitude, res.guess_latitude = best.lonlat
            res.heading_deg = best.heading_deg
            if reason is None:
                res.longitude, res.latitude = best.lonlat
        if best.h is not None and best.inlier_mask is not None:
            res.detail = self._detail(best)
            lon, lat = pixel_to_lonlat(
                best.tile.affine,
                self.manifest.crs,
                res.detail.footprint_tile_px[:, 0],
                res.detail.footprint_tile_px[:, 1],
            )
            if np.all(np.isfinite(lon)) and np.all(np.isfinite(lat)):
                res.footprint_lonlat = [(float(a), float(b)) for a, b in zip(lon, lat, strict=True)]
        return res

    @staticmethod
    def _detail(h: Hypothesis) -> MatchDetail:
        assert h.h is not None and h.inlier_mask is not None and h.pts_work is not None and h.pts_tile is not None
        inv = np.linalg.inv(h.view.affine)
        photo_pts = project(inv, h.pts_work[h.inlier_mask])
        w0, h0 = h.view.original_size
        corners = np.array([[0, 0], [w0, 0], [w0, h0], [0, h0]], float)
        fp = project(h.h @ h.view.affine, corners)
        work_h, work_w = h.view.image.shape[:2]
        return MatchDetail(
            h.tile.id,
            photo_pts,
            h.pts_tile[h.inlier_mask],
            fp,
            h.nadir_tile_px or (float("nan"), float("nan")),
            h.view.rotation_deg,
            footprint_scale(h.h, work_w, work_h),
            h.nadir_sigma_px,
        )


def _to_photo_pixels(result: LocalizationResult, factor: float) -> None:
    """Express a result's photo-side points in full-size photo pixels (the photo was decoded ``1/factor``)."""
    if result.detail is not None:
        result.detail.photo_points = result.detail.photo_points * factor


def localize_file(
    localizer: Localizer,
    path: str | Path,
    *,
    heading_offset_deg: float = 0.0,
    prior: Prior | None = None,
    fill_metadata: Callable[[PhotoMetadata], PhotoMetadata] | None = None,
) -> LocalizationResult:
    """One photo file: read it and its metadata, apply the heading offset, localize. Never raises for the photo.

    ``fill_metadata`` may complete the photo's metadata before localization (e.g. from autopilot telemetry)."""
    t0 = time.perf_counter()
    try:
        image, meta = load_photo(path, min_long_side=localizer.decode_long_side)
    except ImageReadError as exc:
        return LocalizationResult(Path(path).name, "no_fix:unreadable_image", message=str(exc))
    if fill_metadata is not None:
        meta = fill_metadata(meta)
    if heading_offset_deg:
        meta = meta.with_heading_offset(heading_offset_deg)
    result = localizer.localize(image, meta, prior, filename=Path(path).name)
    result.time_s = time.perf_counter() - t0
    # recorded for scoring only (the estimate never reads the photo's GPS)
    result.extra["exif_latitude"], result.extra["exif_longitude"] = meta.latitude, meta.longitude
    return result
