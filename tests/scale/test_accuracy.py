"""Per-fix sigma from a homography's inliers: calibrated against the actual error on synthetic fits."""

from __future__ import annotations

import cv2
import numpy as np

from wildnav.accuracy import fix_sigma_m


def test_sigma_matches_empirical_error():
    rng = np.random.default_rng(1)
    h_true = np.array([[0.9, -0.2, 300.0], [0.25, 0.85, 200.0], [1e-5, -2e-5, 1.0]])
    centre = (320.0, 240.0)
    c_true = cv2.perspectiveTransform(np.array([[centre]]), h_true)[0, 0]
    errors, sigmas = [], []
    for _ in range(200):
        n = int(rng.integers(15, 120))
        src = rng.uniform([0, 0], [640, 480], (n, 2))
        dst = cv2.perspectiveTransform(src[None], h_true)[0] + rng.normal(0, 1.5, (n, 2))
        h, _ = cv2.findHomography(src, dst, 0)
        est = cv2.perspectiveTransform(np.array([[centre]]), h)[0, 0]
        errors.append(np.linalg.norm(est - c_true) * 0.3)
        sigmas.append(fix_sigma_m(h, src, dst, centre, gsd_m=0.3, floor_px=0.0))
    errors, sigmas = np.array(errors), np.array(sigmas)
    within = np.mean(errors <= 2 * sigmas)
    assert 0.9 <= within <= 1.0  # 2 DRMS holds ~95-98 % of a 2-D Gaussian
    assert np.corrcoef(sigmas, errors)[0, 1] > 0.3  # fewer inliers -> larger sigma and larger error


def test_too_few_inliers_give_none():
    assert fix_sigma_m(np.eye(3), np.zeros((4, 2)), np.zeros((4, 2)), (0, 0), 0.3) is None
