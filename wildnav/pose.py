"""Camera pose from a photo-to-ground homography (flat ground, known intrinsics).

The homography from ground coordinates to pixels is ``K [r1 r2 t]`` up to scale (see
:func:`wildnav.camera.homography_ground_to_image`). Given the intrinsics, its decomposition gives the
camera's centre above the ground and its attitude, so the point straight below the camera comes from the
image itself rather than from the gimbal angles the photo recorded (a 2.5 degree tilt that the metadata
does not report moves the nadir by ~5 m at 120 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from wildnav.camera import CameraModel


@dataclass(frozen=True)
class PlanePose:
    """A camera above a plane, in the plane's frame (x, y on the plane, z up, same units as the homography)."""

    x: float
    y: float
    height: float
    tilt_deg: float  # angle between the optical axis and straight down
    rotation: np.ndarray  # 3x3, plane frame -> camera frame


def pose_from_homography(h_image_to_plane: np.ndarray, camera: CameraModel) -> PlanePose | None:
    """Decompose ``h_image_to_plane`` (pixels -> plane x, y) into the camera's pose; None when degenerate.

    The plane coordinates should be local (near zero over the footprint) for good conditioning.
    """
    h = np.asarray(h_image_to_plane, float)
    if h.shape != (3, 3) or not np.all(np.isfinite(h)) or abs(np.linalg.det(h)) < 1e-300:
        return None
    g = np.linalg.inv(camera.K) @ np.linalg.inv(h)  # plane -> normalised camera rays, ~ [r1 r2 t]
    n1, n2 = np.linalg.norm(g[:, 0]), np.linalg.norm(g[:, 1])
    if not (n1 > 0 and n2 > 0):
        return None
    g = g / math.sqrt(n1 * n2)
    for sign in (1.0, -1.0):  # the scale's sign: the one that puts the camera above the plane
        r1, r2, t = sign * g[:, 0], sign * g[:, 1], sign * g[:, 2]
        u, _, vt = np.linalg.svd(np.column_stack([r1, r2, np.cross(r1, r2)]))
        rot = u @ vt
        centre = -rot.T @ t
        if np.linalg.det(rot) > 0 and np.all(np.isfinite(centre)) and centre[2] > 0:
            break
    else:
        return None
    # the plane point seen at the principal point must lie in front of the camera (rejects mirror images)
    seen = h @ np.array([camera.cx, camera.cy, 1.0])
    if not abs(seen[2]) > 0:
        return None
    depth = (rot @ np.array([seen[0] / seen[2], seen[1] / seen[2], 0.0]) + t)[2]
    if not depth > 0:
        return None
    axis = rot.T @ np.array([0.0, 0.0, 1.0])  # optical axis in the plane frame
    tilt = math.degrees(math.acos(float(np.clip(-axis[2], -1.0, 1.0))))
    return PlanePose(float(centre[0]), float(centre[1]), float(centre[2]), tilt, rot)


def focal_from_homography(
    h_image_to_plane: np.ndarray, width: int, height: int, *, max_residual: float = 0.1
) -> float | None:
    """Focal length (px) of a camera with square pixels and its principal point at the image centre, from one
    image -> plane homography (Zhang's constraints: the plane's axes, seen through ``K^-1``, are orthogonal and
    equally long); None where the view is too close to nadir to tell (the constraints vanish there) or they
    disagree by more than ``max_residual`` (relative).

    For photos without a focal length: with it, :func:`pose_from_homography` finds where the camera stood.
    """
    h = np.asarray(h_image_to_plane, float)
    if h.shape != (3, 3) or not np.all(np.isfinite(h)) or abs(np.linalg.det(h)) < 1e-300:
        return None
    shift = np.array([[1.0, 0.0, -width / 2.0], [0.0, 1.0, -height / 2.0], [0.0, 0.0, 1.0]])
    a = shift @ np.linalg.inv(h)  # plane -> centred pixels, ~ diag(f, f, 1) [r1 r2 t]
    a = a / np.linalg.norm(a[:2, :2])
    (a11, a12), (a21, a22), (a31, a32) = a[0, :2], a[1, :2], a[2, :2]
    # w = 1/f^2 solves  w * b + c = 0  for both constraints
    b = np.array([a11 * a12 + a21 * a22, a11**2 + a21**2 - a12**2 - a22**2])
    c = np.array([a31 * a32, a31**2 - a32**2])
    bb = float(b @ b)
    if not bb > 0:
        return None
    w = -float(b @ c) / bb
    if not w > 0:
        return None
    f = 1.0 / math.sqrt(w)
    # the perspective part must be well above noise: tilt ~ atan(f * |(a31, a32)| / |a[:2,:2]| scale)
    persp = f * math.hypot(a31, a32) / math.sqrt(0.5)
    if persp < math.tan(math.radians(5.0)):
        return None
    residual = float(np.linalg.norm(w * b + c)) / max(float(np.linalg.norm(c)), 1e-300)
    if residual > max_residual or not 0.2 * max(width, height) <= f <= 5.0 * max(width, height):
        return None
    return f


def perspective_tilt_deg(h_image_to_plane: np.ndarray, width: int, height: int, focal_px: float) -> float | None:
    """Tilt from nadir (degrees) that the perspective part of ``h_image_to_plane`` shows for a camera of focal
    length ``focal_px`` (square pixels, principal point at the image centre); None when degenerate.

    Where the pose cannot be resolved (no focal length and no self-calibration, or an implausible pose), this
    still tells a straight-down camera from an oblique one: the image -> plane map of a nadir camera is affine.
    """
    h = np.asarray(h_image_to_plane, float)
    if h.shape != (3, 3) or not np.all(np.isfinite(h)) or abs(np.linalg.det(h)) < 1e-300 or not focal_px > 0:
        return None
    shift = np.array([[1.0, 0.0, -width / 2.0], [0.0, 1.0, -height / 2.0], [0.0, 0.0, 1.0]])
    a = shift @ np.linalg.inv(h)  # plane -> centred pixels, ~ K [r1 r2 t] up to scale
    k_inv = np.diag([1.0 / focal_px, 1.0 / focal_px, 1.0])
    m = k_inv @ a  # ~ [r1 r2 t] up to scale
    r1, r2 = m[:, 0], m[:, 1]
    n = np.cross(r1, r2)  # the plane's normal in the camera frame (not normalised)
    norm = float(np.linalg.norm(n))
    if not norm > 0:
        return None
    return math.degrees(math.acos(min(1.0, abs(float(n[2])) / norm)))
