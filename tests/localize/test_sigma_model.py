"""The fix's sigma model: the map's registration floor and the homography pose's half-sampled noise."""

from __future__ import annotations

import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from wildnav.accuracy import MAP_FLOOR_GSD, result_sigma_m
from wildnav.camera import CameraModel, CameraPose, image_to_ground
from wildnav.localize.config import PositionConfig
from wildnav.localize.position import PositionEstimator
from wildnav.pose import pose_from_homography

CAM = CameraModel.from_diagonal_fov(1024, 768, 82.9)


def _detail(photo: np.ndarray, tile: np.ndarray, nadir_tile: tuple[float, float], pose_px: float = 0.0):
    return SimpleNamespace(detail=SimpleNamespace(photo_points=photo, tile_points=tile, nadir_tile_px=nadir_tile,
                                                  work_px_tile_px=float("nan"), nadir_sigma_px=pose_px))


def test_exact_inliers_get_the_keypoint_and_map_floors():
    """No residual: 0.5 px of keypoint floor and MAP_FLOOR_GSD px of map registration, in quadrature."""
    rng = np.random.default_rng(0)
    photo = rng.uniform([0, 0], [1024, 768], (80, 2))
    h = np.array([[0.8, -0.3, 400.0], [0.3, 0.8, 250.0], [0.0, 0.0, 1.0]])
    tile = cv2.perspectiveTransform(photo[None], h)[0]
    nadir = tuple(cv2.perspectiveTransform(np.array([[[512.0, 384.0]]]), h)[0, 0])
    gsd = 0.3
    assert pytest.approx(0.71) == MAP_FLOOR_GSD
    assert result_sigma_m(_detail(photo, tile, nadir), gsd) == pytest.approx(0.2605, abs=0.002)  # 0.3 x |0.5, 0.71|
    assert result_sigma_m(_detail(photo, tile, nadir), gsd, map_floor_gsd=0.0) == pytest.approx(0.15, abs=0.002)
    # a pose's 2 px of noise adds in quadrature: 0.3 x |0.5, 0.71, 2|
    assert result_sigma_m(_detail(photo, tile, nadir, 2.0), gsd) == pytest.approx(0.6547, abs=0.003)


def _inliers(rng: np.random.Generator, pose: CameraPose, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` photo points of ``pose`` with 1 px of noise, and their exact ground points."""
    u, v = rng.uniform(0, CAM.width, n), rng.uniform(0, CAM.height, n)
    return np.column_stack([u, v]) + rng.normal(0, 1.0, (n, 2)), image_to_ground(CAM, pose, u, v)


def _nadir_of(h_local: np.ndarray):
    got = pose_from_homography(h_local, CAM)
    return None if got is None else (np.array([got.x, got.y]), got)


def test_half_sampled_pose_sigma_covers_the_pose_error():
    """The pose's nadir from 40 noisy inliers of a tilted camera, 60 times: its half-sampled sigma (x
    pose_sigma_factor) holds >= 90 % of the errors within 2 sigma and none beyond 4 sigma, and is not inflated
    past use (RMS error / sigma >= 0.5)."""
    rng = np.random.default_rng(3)
    est = PositionEstimator(PositionConfig(), gsd_m=1.0)
    ratios = []
    for _ in range(60):
        pose = CameraPose(0.0, 0.0, float(rng.uniform(80, 150)), float(rng.uniform(0, 360)),
                          -90.0 + float(rng.normal(0, 4)), float(rng.normal(0, 4)))
        photo, ground = _inliers(rng, pose, 40)
        h, _ = cv2.findHomography(photo, ground, 0)
        full = _nadir_of(h)
        assert full is not None
        sigma = est.pose_nadir_sigma_px((photo, ground), np.eye(3), _nadir_of, full[0])
        assert sigma is not None and sigma > 0
        ratios.append(math.hypot(*full[0]) / sigma)
    ratios = np.array(ratios)
    assert np.mean(ratios <= 2.0) >= 0.9
    assert ratios.max() <= 4.0
    assert 0.5 <= math.sqrt(np.mean(ratios**2)) <= 1.1


def test_half_samples_depend_on_the_points_not_their_order():
    """The pose sigma's halves: the same for the inliers in any order, and one inlier more changes each by about
    one point, so the sigma moves by little (a seeded draw over the indices changed most of every half)."""
    from wildnav.localize.position import half_samples

    rng = np.random.default_rng(5)
    pts = rng.uniform(0, 1400, (120, 2))
    halves = half_samples(pts, 8)
    assert [len(h) for h in halves] == [60] * 8 and len({tuple(h) for h in halves}) == 8
    perm = rng.permutation(len(pts))
    as_sets = [{tuple(p) for p in pts[h]} for h in halves]
    assert as_sets == [{tuple(p) for p in pts[perm][h]} for h in half_samples(pts[perm], 8)]
    more = np.vstack([pts, [[700.5, 600.25]]])
    assert all(len(a ^ {tuple(p) for p in more[h]}) <= 2 for a, h in zip(as_sets, half_samples(more, 8), strict=True))

    # the sigma itself: unchanged by the order, within a few per cent for one inlier more
    est = PositionEstimator(PositionConfig(), gsd_m=1.0)
    photo, ground = _inliers(rng, CameraPose(0.0, 0.0, 120.0, 30.0, -86.0, 2.0), 121)

    def sigma(idx: np.ndarray) -> float:
        full = _nadir_of(cv2.findHomography(photo[idx], ground[idx], 0)[0])
        return est.pose_nadir_sigma_px((photo[idx], ground[idx]), np.eye(3), _nadir_of, full[0])

    base = sigma(np.arange(120))
    assert sigma(rng.permutation(120)) == pytest.approx(base, rel=1e-5)  # float rounding of the refits
    assert sigma(np.arange(121)) == pytest.approx(base, rel=0.05)
