"""Per-fix horizontal accuracy (1-sigma metres) from a homography's inlier geometry.

The homography ``H`` (8 parameters, ``h33 = 1``) is treated as a least-squares fit to its inliers: with
residual variance ``s2 = sum |r_i|^2 / (2N - 8)`` (in destination pixels) and ``J`` the Jacobian of the
projected inlier points with respect to the parameters, ``cov(h) = s2 (J^T J)^-1``. That covariance is
propagated through the Jacobian of ``H(p)`` at the point of interest (the nadir pixel) to a 2x2 pixel
covariance, whose root trace (the DRMS, sqrt(sigma_x^2 + sigma_y^2)) times the map GSD is the fix's
horizontal 1-sigma. Points are Hartley-normalised first for a well-conditioned ``J^T J``.

:func:`result_sigma_m` adds in quadrature what no fit of one photo sees: the map's own registration
(``MAP_FLOOR_GSD`` x the map GSD).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def _normaliser(pts: np.ndarray) -> np.ndarray:
    c = pts.mean(axis=0)
    d = np.sqrt(((pts - c) ** 2).sum(axis=1)).mean()
    s = math.sqrt(2.0) / max(d, 1e-9)
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def _apply(h: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ph = np.column_stack([pts, np.ones(len(pts))]) @ h.T
    return ph[:, :2] / ph[:, 2:3], ph[:, 2]


def _jacobian(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(2N, 8) derivative of the projected points with respect to h11..h32 (h33 fixed at 1)."""
    proj, w = _apply(h, pts)
    x, y = pts[:, 0], pts[:, 1]
    u, v = proj[:, 0], proj[:, 1]
    n = len(pts)
    j = np.zeros((2 * n, 8))
    j[0::2, 0], j[0::2, 1], j[0::2, 2] = x / w, y / w, 1 / w
    j[0::2, 6], j[0::2, 7] = -u * x / w, -u * y / w
    j[1::2, 3], j[1::2, 4], j[1::2, 5] = x / w, y / w, 1 / w
    j[1::2, 6], j[1::2, 7] = -v * x / w, -v * y / w
    return j


def point_covariance(h: np.ndarray, src: np.ndarray, dst: np.ndarray, point: tuple[float, float]) -> np.ndarray | None:
    """2x2 covariance (destination pixels^2) of ``H(point)`` from the inliers ``src -> dst``; None if too few."""
    src = np.asarray(src, float).reshape(-1, 2)
    dst = np.asarray(dst, float).reshape(-1, 2)
    if len(src) < 5 or len(src) != len(dst):
        return None
    ts, td = _normaliser(src), _normaliser(dst)
    hn = td @ np.asarray(h, float) @ np.linalg.inv(ts)
    if abs(hn[2, 2]) < 1e-12:
        return None
    hn = hn / hn[2, 2]
    sn = _apply(ts, src)[0]
    dn = _apply(td, dst)[0]
    pred, _ = _apply(hn, sn)
    dof = 2 * len(src) - 8
    s2 = float(((dn - pred) ** 2).sum()) / dof
    j = _jacobian(hn, sn)
    try:
        cov_h = s2 * np.linalg.inv(j.T @ j)
    except np.linalg.LinAlgError:
        return None
    pn = _apply(ts, np.array([point], float))[0]
    g = _jacobian(hn, pn)
    cov_n = g @ cov_h @ g.T
    scale = td[0, 0]  # isotropic normalisation of the destination
    return cov_n / scale**2


def fix_sigma_m(
    h: np.ndarray,
    src: np.ndarray,
    dst: np.ndarray,
    point: tuple[float, float],
    gsd_m: float,
    *,
    floor_px: float = 0.5,
    inflation: float = 1.0,
) -> float | None:
    """Horizontal 1-sigma (DRMS) metres of the ground point ``H(point)``, ``H`` mapping photo to tile pixels.

    ``floor_px`` adds in quadrature the sub-pixel error no fit removes; ``inflation`` scales the result
    (calibrated on a development set; see the README).
    """
    cov = point_covariance(h, src, dst, point)
    if cov is None or not np.all(np.isfinite(cov)):
        return None
    px = math.sqrt(max(float(np.trace(cov)), 0.0) + floor_px**2)
    return inflation * px * gsd_m


#: Radial (DRMS) 1-sigma of the map's own registration, in map pixels, added in quadrature to every fix's sigma:
#: the tiles are resampled from the source (EPSG:3857 -> UTM, bilinear), whose georeferencing is checked to under
#: 1 px (../shared/data/real/README.md: phase correlation between overlapping tiles); 0.5 px per axis as a
#: 1-sigma is 0.71 px radial. No photo's inliers can show it (a fix can be no better than the map it is read on).
MAP_FLOOR_GSD = 0.71


def result_sigma_m(result: Any, gsd_m: float, *, map_floor_gsd: float = MAP_FLOOR_GSD, **kwargs: Any) -> float | None:
    """1-sigma metres (radial: DRMS) of a localization result from its inlier pairs (``result.detail``); None
    without them.

    The photo -> tile homography is refitted by least squares on the inliers (what the robust fit kept), and
    the point of interest is the nadir's tile pixel mapped back into the photo. The pose's noise (when the
    homography pose placed the nadir) and ``map_floor_gsd`` x ``gsd_m`` (the map's registration) add in
    quadrature.
    """
    import cv2

    detail = getattr(result, "detail", None)
    if detail is None or len(detail.photo_points) < 5:
        return None
    src = np.asarray(detail.photo_points, np.float64)
    dst = np.asarray(detail.tile_points, np.float64)
    h, _ = cv2.findHomography(src, dst, 0)
    if h is None or not np.all(np.isfinite(detail.nadir_tile_px)):
        return None
    nadir = np.linalg.solve(h, np.array([*detail.nadir_tile_px, 1.0]))
    if abs(nadir[2]) < 1e-12:
        return None
    work_scale = float(getattr(detail, "work_px_tile_px", float("nan")))
    if "floor_px" not in kwargs and math.isfinite(work_scale) and work_scale > 1.0:
        # keypoints are located to ~0.5 px of the image they were detected in: when the working photo is
        # coarser than the tile, that is 0.5 working px (bench/RESULTS.md "scale": sigma coverage)
        kwargs["floor_px"] = 0.5 * work_scale
    sigma = fix_sigma_m(h, src, dst, (float(nadir[0] / nadir[2]), float(nadir[1] / nadir[2])), gsd_m, **kwargs)
    pose_px = float(getattr(detail, "nadir_sigma_px", 0.0) or 0.0)
    if sigma is not None and math.isfinite(pose_px) and pose_px > 0:
        # the homography pose placed the nadir: its own noise (half-sampled, wildnav.localize) adds in quadrature
        sigma = math.hypot(sigma, kwargs.get("inflation", 1.0) * pose_px * gsd_m)
    if sigma is not None:
        sigma = math.hypot(sigma, map_floor_gsd * gsd_m)
        layer = float(getattr(detail, "layer_sigma_m", 0.0) or 0.0)
        if math.isfinite(layer) and layer > 0:  # a refreshed layer is placed as well as the fixes it was made from
            sigma = math.hypot(sigma, layer)
    return sigma
