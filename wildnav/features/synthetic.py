"""Textured test images, synthetically warped copies, and the homography check used by tests and benchmarks."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from wildnav.features.base import Features, Matches


def textured_image(width: int, height: int, seed: int = 0) -> np.ndarray:
    """An aerial-looking RGB texture: multi-scale noise fields, parcels, roads and roofs (HxWx3 uint8)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width, 3), np.float32)
    for cell, amp in ((64, 60.0), (16, 30.0), (4, 18.0), (2, 10.0)):  # value noise at four scales
        small = rng.random((height // cell + 2, width // cell + 2, 3)).astype(np.float32)
        img += amp * cv2.resize(small, (width + 2 * cell, height + 2 * cell), interpolation=cv2.INTER_CUBIC)[
            cell : cell + height, cell : cell + width
        ]
    img += 60.0
    n = max(8, width * height // 2500)
    for _ in range(n):  # parcels and roofs
        cx, cy = rng.integers(0, width), rng.integers(0, height)
        w, h = rng.integers(8, 60, size=2)
        angle = float(rng.uniform(0, 180))
        box = cv2.boxPoints(((float(cx), float(cy)), (float(w), float(h)), angle)).astype(np.int32)
        cv2.fillConvexPoly(img, box, tuple(float(v) for v in rng.uniform(20, 235, 3)), lineType=cv2.LINE_AA)
    for _ in range(max(2, n // 8)):  # roads
        p0 = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        p1 = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        cv2.line(img, p0, p1, (190.0, 185.0, 175.0), int(rng.integers(2, 7)), lineType=cv2.LINE_AA)
    for _ in range(n // 2):  # trees
        c = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        cv2.circle(img, c, int(rng.integers(2, 9)), (40.0, float(rng.uniform(70, 120)), 40.0), -1, cv2.LINE_AA)
    img += rng.normal(0, 3.0, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def warp_homography(width: int, height: int, *, angle_deg: float = 20.0, scale: float = 0.85,
                    perspective: float = 2e-4, shift: tuple[float, float] = (12.0, -8.0)) -> np.ndarray:
    """A homography (OpenCV pixel-centre frame) rotating/scaling about the image centre, with perspective."""
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    t0 = np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1]], float)
    a = np.deg2rad(angle_deg)
    rs = np.array([[scale * np.cos(a), -scale * np.sin(a), 0], [scale * np.sin(a), scale * np.cos(a), 0], [0, 0, 1]])
    p = np.array([[1, 0, 0], [0, 1, 0], [perspective, -0.5 * perspective, 1]], float)
    t1 = np.array([[1, 0, cx + shift[0]], [0, 1, cy + shift[1]], [0, 0, 1]], float)
    return t1 @ p @ rs @ t0


def warped_copy(image: np.ndarray, homography: np.ndarray, *, gain: float = 1.15, bias: float = 12.0) -> np.ndarray:
    """``image`` warped by ``homography`` with a brightness change (outside pixels black)."""
    h, w = image.shape[:2]
    out = cv2.warpPerspective(image, homography, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return np.clip(out.astype(np.float32) * gain + bias * (out.max(axis=2, keepdims=True) > 0), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class HomographyCheck:
    """Result of fitting a homography to matches and comparing it with the true one."""

    matches: int
    inliers: int
    centre_error_px: float  # distance between the true and estimated image of the source centre


def check_homography(f0: Features, f1: Features, matches: Matches, true_h: np.ndarray,
                     ransac_px: float = 3.0) -> HomographyCheck:
    """Fit a RANSAC homography f0 -> f1 and measure where it sends the centre of image 0 vs ``true_h``."""
    if len(matches) < 4:
        return HomographyCheck(len(matches), 0, float("inf"))
    p0 = f0.keypoints[matches.indices[:, 0]].astype(np.float64) - 0.5  # corner-origin -> OpenCV pixel centres
    p1 = f1.keypoints[matches.indices[:, 1]].astype(np.float64) - 0.5
    h_est, inl = cv2.findHomography(p0, p1, cv2.USAC_MAGSAC, ransac_px, maxIters=10000, confidence=0.9999)
    if h_est is None:
        return HomographyCheck(len(matches), 0, float("inf"))
    w, h = f0.image_size
    c = np.array([[[(w - 1) / 2.0, (h - 1) / 2.0]]])
    err = np.linalg.norm(cv2.perspectiveTransform(c, h_est) - cv2.perspectiveTransform(c, true_h))
    return HomographyCheck(len(matches), int(inl.sum()), float(err))
