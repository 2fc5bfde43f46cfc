"""Verification: match one view against one tile, fit a robust homography, place the fix, check the geometry.

Per (view, tile): the coarse window (:func:`wildnav.localize.ranking.coarse_windows`) keeps the tile and photo
keypoints near their mutual nearest neighbours; a homography on those neighbours alone is accepted when it has
``fast_min_inliers`` inliers and passes every check (no full matcher); else the full matcher (LightGlue, or
mutual NN for SIFT) runs on the window. Then ``cv2.USAC_MAGSAC``, the position stage, and the acceptance checks
of :mod:`wildnav.acceptance`. ``verify(..., exhaustive=True)`` (the retry, :mod:`wildnav.localize.retry`): the full
matcher on every keypoint of both, no fast path, no window, no caps.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from wildnav.acceptance import AcceptanceConfig, check_geometry, project
from wildnav.camera import CameraModel
from wildnav.features.base import Features
from wildnav.geo import GEOD
from wildnav.localize.config import VerificationConfig
from wildnav.localize.position import PositionEstimator
from wildnav.localize.ranking import coarse_windows
from wildnav.localize.views import View
from wildnav.mapformat import TileRecord


@dataclass
class Hypothesis:
    """One (view, tile) pair after verification: its homography, position and what rejected it (``reason``)."""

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
    method: str | None = None  # "fast": the window's mutual neighbours; "full": the full matcher; "retry": exhaustive
    restricted: bool = False  # the full matcher saw only some keypoints (coarse window or caps): a retry may differ


def capped(features: Features, rows: np.ndarray | None, cap: int) -> np.ndarray | None:
    """``rows`` of ``features`` (None: all) cut to their ``cap`` strongest (:meth:`Features.strongest`); unchanged
    when within the cap (``cap`` 0: no cap)."""
    if not cap or (len(features) if rows is None else len(rows)) <= cap:
        return rows
    return features.strongest(cap, among=rows)


class Verifier:
    """Verifies (view, tile) hypotheses against one cache level's tile features."""

    def __init__(
        self,
        tile_features: Mapping[str, Features],
        matcher: Any,
        config: VerificationConfig,
        acceptance: AcceptanceConfig,
        position: PositionEstimator,
        *,
        rank_photo_keypoints: int = 1024,
    ) -> None:
        self.tile_features = tile_features
        self.matcher = matcher
        self.config = config
        self.acceptance = acceptance
        self.position = position
        self.rank_photo_keypoints = rank_photo_keypoints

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
        exhaustive: bool = False,
    ) -> Hypothesis:
        """Full matcher + robust homography between a view and a tile; position and acceptance checks.

        With ``camera`` (intrinsics of the original photo) the position stage may place the nadir from the
        homography's pose, so a tilt the metadata does not record does not move the fix; else ``nadir_orig``
        (original photo px, from the recorded attitude) is used. Without ``attitude_known`` the tilt is an
        uncertainty (:meth:`PositionEstimator.nadir_from_pose`). ``exhaustive``: every keypoint of both to the full
        matcher (method ``"retry"``)."""
        cfg = self.config
        hyp = Hypothesis(view, tile, rank_score)
        f0 = view.features
        f1 = self.tile_features[tile.id]
        if f0 is None or len(f0) < 4 or len(f1) < 4:
            return hyp
        if exhaustive:
            return self.match_and_fit(hyp, f0, f1, "retry", nadir_orig=nadir_orig, camera=camera,
                                      altitude_m=altitude_m, attitude_known=attitude_known)  # fmt: skip
        sub = None
        photo_sub = None
        window = cfg.coarse_window and len(f1) > cfg.coarse_window_min_keypoints
        both = None
        if window or cfg.fast_verify:
            both = coarse_windows(
                f0, f1, max_photo_keypoints=self.rank_photo_keypoints, min_similarity=cfg.window_min_similarity
            )
        if both is not None and cfg.fast_verify and len(both.photo_idx) >= cfg.fast_min_inliers:
            fast = self.fit(
                Hypothesis(view, tile, rank_score), f0.keypoints[both.photo_idx], f1.keypoints[both.tile_idx],
                nadir_orig=nadir_orig, camera=camera, altitude_m=altitude_m, attitude_known=attitude_known,
            )  # fmt: skip
            if fast.reason is None and fast.inliers >= cfg.fast_min_inliers:
                fast.method = "fast"
                return fast
        if both is not None and window:
            if not both.tile_keep.all():
                sub = np.flatnonzero(both.tile_keep)
            if cfg.photo_window and not both.photo_keep.all():
                photo_sub = np.flatnonzero(both.photo_keep)
        sub = capped(f1, sub, cfg.match_tile_keypoints)
        photo_sub = capped(f0, photo_sub, cfg.match_photo_keypoints)
        hyp.restricted = sub is not None or photo_sub is not None
        if sub is not None:
            f1 = f1.subset(sub)
        if photo_sub is not None:
            f0 = f0.subset(photo_sub)
        return self.match_and_fit(hyp, f0, f1, "full", nadir_orig=nadir_orig, camera=camera, altitude_m=altitude_m,
                                  attitude_known=attitude_known)  # fmt: skip

    def match_and_fit(self, hyp: Hypothesis, f0: Features, f1: Features, method: str, **fit_kw: Any) -> Hypothesis:
        """The full matcher on ``f0`` (the view's) and ``f1`` (the tile's), then :meth:`fit`."""
        m = self.matcher.match(f0, f1)
        hyp.method = method
        return self.fit(hyp, f0.keypoints[m.indices[:, 0]], f1.keypoints[m.indices[:, 1]], **fit_kw)

    def fit(
        self,
        hyp: Hypothesis,
        p0: np.ndarray,
        p1: np.ndarray,
        *,
        nadir_orig: tuple[float, float],
        camera: CameraModel | None,
        altitude_m: float | None,
        attitude_known: bool = True,
    ) -> Hypothesis:
        """Robust homography on tentative matches ``p0`` (working px) -> ``p1`` (tile px), position, checks."""
        view, tile = hyp.view, hyp.tile
        hyp.matches = len(p0)
        if len(p0) < 4:
            return hyp
        p0 = np.asarray(p0, np.float64)
        p1 = np.asarray(p1, np.float64)
        # in the order of their tile points (the map's cache: the same for every runtime), not the photo's: MAGSAC's
        # draws follow the order, and two runtimes may list the same photo keypoints in another order
        order = np.lexsort((p0[:, 1], p0[:, 0], p1[:, 1], p1[:, 0]))
        p0, p1 = p0[order], p1[order]
        h, mask = cv2.findHomography(
            p0, p1, cv2.USAC_MAGSAC, self.config.ransac_px, maxIters=self.config.ransac_iterations, confidence=0.999
        )
        if h is None or mask is None:
            hyp.reason = "degenerate_homography"
            return hyp
        inl = mask.ravel().astype(bool)
        if self.config.refit_inliers and inl.sum() >= 4:
            # least squares on MAGSAC's inliers: MAGSAC's own estimate is the model of its best draw, which can change
            # with a 1e-5 px change of the input (ONNX Runtime's keypoints against torch's moved a fix 0.7 m); the refit
            # moves as little as its input does (bench/RESULTS.md "runtime")
            refit, _ = cv2.findHomography(p0[inl], p1[inl], 0)
            if refit is not None and np.all(np.isfinite(refit)):
                h = refit
        hyp.h, hyp.inlier_mask, hyp.inliers = h, inl, int(inl.sum())
        hyp.pts_work, hyp.pts_tile = p0, p1
        h_orig = h @ view.affine
        recorded = project(h, project(view.affine, np.array([nadir_orig])))[0]
        nt, hyp.nadir_sigma_px = self.position.nadir(
            h_orig, tile, view.original_size, recorded, camera=camera, altitude_m=altitude_m,
            attitude_known=attitude_known, inliers=(project(np.linalg.inv(view.affine), p0[inl]), p1[inl]),
        )  # fmt: skip
        hyp.nadir_tile_px = (float(nt[0]), float(nt[1]))
        if np.all(np.isfinite(nt)):
            lon, lat = tile.pixel_to_lonlat(nt[0], nt[1])
            hyp.lonlat = (float(lon), float(lat))
            # heading: direction on the ground of the photo's "up" at the nadir pixel (both points through the
            # homography: the pose may have moved the fix, not the photo's axes)
            ends = project(h_orig, np.array([nadir_orig, [nadir_orig[0], nadir_orig[1] - 0.1 * view.original_size[1]]]))
            if np.all(np.isfinite(ends)):
                lon0, lat0 = tile.pixel_to_lonlat(ends[:, 0], ends[:, 1])
                az, _, _ = GEOD.inv(float(lon0[0]), float(lat0[0]), float(lon0[1]), float(lat0[1]))
                hyp.heading_deg = float(az % 360.0)
        work_h, work_w = view.image.shape[:2]
        hyp.reason = check_geometry(
            self.acceptance,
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
