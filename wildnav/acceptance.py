"""Geometric acceptance checks of a photo -> tile homography (configurable, each with its ``no_fix`` reason).

A hypothesis is accepted only when all checks pass, in this order:

==========================  ===============================================================================
reason                      check (AcceptanceConfig field)
==========================  ===============================================================================
``few_matches``             RANSAC inliers >= ``min_inliers``
``low_inlier_ratio``        inliers / tentative matches >= ``min_inlier_ratio``
``degenerate_homography``   finite, orientation-preserving homography whose image of the working photo is
                            a convex quadrilateral, with local anisotropy <= ``max_anisotropy``
``implausible_scale``       footprint scale (tile px per working px, sqrt of the area ratio) within
                            ``[1 / max_scale_error, max_scale_error]`` of the expected scale (1 when the
                            photo was scaled to the map GSD from altitude and focal length)
``outside_tile``            the projected nadir point lies inside the tile, grown by ``tile_margin`` x size
``ambiguous``               the best competing hypothesis that disagrees by more than ``agree_m`` metres has
                            fewer than ``max_second_ratio`` x the best one's inliers
==========================  ===============================================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AcceptanceConfig:
    """Thresholds of the acceptance checks (see the module docstring)."""

    min_inliers: int = 15
    min_inlier_ratio: float = 0.15
    max_anisotropy: float = 3.0
    max_scale_error: float = 1.6
    max_scale_error_unknown: float = 2.2  # when altitude/focal length are unknown (a scale search ran)
    tile_margin: float = 0.0
    agree_m: float = 30.0
    max_second_ratio: float = 0.8


def project(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 3x3 homography to (N, 2) points."""
    p = np.column_stack([pts, np.ones(len(pts))]) @ h.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / p[:, 2:3]


def footprint_scale(h: np.ndarray, width: int, height: int) -> float:
    """sqrt(area of the projected ``width`` x ``height`` rectangle / its own area); NaN when degenerate."""
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], float)
    q = project(h, corners)
    if not np.all(np.isfinite(q)):
        return float("nan")
    area = 0.5 * abs(np.dot(q[:, 0], np.roll(q[:, 1], -1)) - np.dot(q[:, 1], np.roll(q[:, 0], -1)))
    return float(np.sqrt(area / (width * height)))


def local_anisotropy(h: np.ndarray, x: float, y: float) -> float:
    """Ratio of the singular values of the homography's Jacobian at ``(x, y)``; inf when singular."""
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    if abs(w) < 1e-12:
        return float("inf")
    u = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w
    v = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w
    jac = np.array([[h[0, 0] - u * h[2, 0], h[0, 1] - u * h[2, 1]], [h[1, 0] - v * h[2, 0], h[1, 1] - v * h[2, 1]]]) / w
    if not np.all(np.isfinite(jac)):
        return float("inf")
    s = np.linalg.svd(jac, compute_uv=False)
    return float(s[0] / s[1]) if s[1] > 1e-12 else float("inf")


def is_degenerate(h: np.ndarray | None, width: int, height: int, max_anisotropy: float) -> bool:
    """True unless ``h`` maps the working photo to a convex, orientation-preserving, not too skewed quad."""
    if h is None or not np.all(np.isfinite(h)):
        return True
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], float)
    q = project(h, corners)
    if not np.all(np.isfinite(q)):
        return True
    # all projected corners in front of the plane at infinity (same sign of w)
    w = np.column_stack([corners, np.ones(4)]) @ h[2]
    if not (np.all(w > 0) or np.all(w < 0)):
        return True
    if not cv2.isContourConvex(q.astype(np.float32).reshape(-1, 1, 2)):
        return True
    signed = np.dot(q[:, 0], np.roll(q[:, 1], -1)) - np.dot(q[:, 1], np.roll(q[:, 0], -1))
    if signed <= 0:  # a mirror image (image y points down, so a proper rotation keeps a positive sign)
        return True
    return local_anisotropy(h, width / 2.0, height / 2.0) > max_anisotropy


def check_geometry(
    cfg: AcceptanceConfig,
    *,
    inliers: int,
    matches: int,
    h: np.ndarray | None,
    work_size: tuple[int, int],
    expected_scale: float,
    scale_known: bool,
    nadir_tile_px: tuple[float, float] | None,
    tile_size: tuple[int, int],
) -> str | None:
    """The first failing check's reason (without the ``ambiguous`` check), or None when all pass."""
    if inliers < cfg.min_inliers:
        return "few_matches"
    if matches <= 0 or inliers / matches < cfg.min_inlier_ratio:
        return "low_inlier_ratio"
    w, hgt = work_size
    if is_degenerate(h, w, hgt, cfg.max_anisotropy):
        return "degenerate_homography"
    assert h is not None
    scale = footprint_scale(h, w, hgt) / expected_scale
    limit = cfg.max_scale_error if scale_known else cfg.max_scale_error_unknown
    if not np.isfinite(scale) or not (1.0 / limit <= scale <= limit):
        return "implausible_scale"
    if nadir_tile_px is None or not all(np.isfinite(nadir_tile_px)):
        return "degenerate_homography"
    tw, th = tile_size
    mx, my = cfg.tile_margin * tw, cfg.tile_margin * th
    x, y = nadir_tile_px
    if not (-mx <= x <= tw + mx and -my <= y <= th + my):
        return "outside_tile"
    return None
