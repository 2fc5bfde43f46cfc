"""Position: the tile pixel under the camera for an accepted homography, and its 1-sigma.

The recorded attitude places the nadir (:func:`wildnav.camera.nadir_pixel` through the homography). With a
focal length (recorded, or estimated from the homography: :func:`wildnav.pose.focal_from_homography`) the
homography's camera pose (:func:`wildnav.pose.pose_from_homography`) may place it instead, when that pose is
plausible and moves the nadir by more than its own noise. A photo that records no attitude is assumed straight
down with a tilt 1-sigma of ``assumed_tilt_deg``, fused with the pose.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from wildnav.acceptance import project
from wildnav.camera import CameraModel
from wildnav.geo import map_to_pixel
from wildnav.localize.config import PositionConfig
from wildnav.mapformat import TileRecord
from wildnav.pose import focal_from_homography, perspective_tilt_deg, pose_from_homography


def half_samples(points: np.ndarray, count: int) -> list[np.ndarray]:
    """``count`` pseudo-random halves of ``points`` ``(n, 2)`` (row indices, ``n // 2`` each, ascending). Each half
    takes the points of the smallest hashes of their coordinates and the half's number: the halves depend on the
    points alone, not on their order, and a point more or less changes a half by about one point. So two matchers
    that find the same inliers in another order (ONNX Runtime and torch) give the same sigma, and nearly the same
    where one inlier differs (seeded draws over the indices changed the sigma by up to 20 %: bench "runtime")."""
    bits = np.ascontiguousarray(points, np.float64).reshape(-1, 2).view(np.uint64)
    key = bits[:, 0] * np.uint64(0x9E3779B97F4A7C15) ^ bits[:, 1]
    halves = []
    for b in range(count):
        z = key + np.uint64((b + 1) * 0xD1B54A32D192ED03 % 2**64)  # splitmix64's finaliser of (point, half)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z ^= z >> np.uint64(31)
        halves.append(np.sort(np.argsort(z, kind="stable")[: len(z) // 2]))
    return halves


class PositionEstimator:
    """Nadir and its 1-sigma (tile px) for the tiles of one map (``gsd_m``: the tiles' ground pixel size)."""

    def __init__(self, config: PositionConfig, gsd_m: float) -> None:
        self.config = config
        self.gsd_m = gsd_m

    def nadir(
        self,
        h_orig_to_tile: np.ndarray,
        tile: TileRecord,
        size: tuple[int, int],
        recorded: np.ndarray,
        *,
        camera: CameraModel | None,
        altitude_m: float | None,
        attitude_known: bool,
        inliers: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, float]:
        """The nadir (tile px) and its 1-sigma (tile px; 0: not measured, the acceptance model's).

        ``recorded``: the nadir the recorded attitude gives (tile px); ``size``: the original photo's (w, h);
        ``inliers``: (original photo px, tile px) of the homography, for the pose's own noise."""
        cfg = self.config
        focal_rel = cfg.pose_focal_rel_sigma[0]
        if camera is None and cfg.pose_from_homography and cfg.self_calibrate:
            camera = self.self_calibrated(h_orig_to_tile, tile, size)
            focal_rel = cfg.pose_focal_rel_sigma[1]
        if camera is not None and cfg.pose_from_homography:
            return self.nadir_from_pose(
                h_orig_to_tile, tile, camera, altitude_m, fallback=recorded, inliers=inliers,
                attitude_known=attitude_known, focal_rel_sigma=focal_rel,
            )  # fmt: skip
        if not attitude_known:
            return recorded, self.tilt_sigma_px(h_orig_to_tile, size, camera, altitude_m)
        return recorded, 0.0

    def nadir_from_pose(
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
        refitted on ``pose_bootstrap`` pseudo-random halves (:func:`half_samples`), and the RMS distance of their
        nadirs from the full one is the nadir's 1-sigma (a half-sample estimate deviates from the full one by about
        the full one's own error), times ``pose_sigma_factor`` (so few half-samples give a sigma uncertain by
        ~18 %). The pose is used only when it moves the nadir by more than ``pose_min_sigmas`` x that sigma and by
        more than height x tan(``pose_min_shift_deg``).

        Where the photo records no attitude (``attitude_known`` False), ``fallback`` (the camera assumed
        straight down) has a 1-sigma of height x tan(``assumed_tilt_deg``): the two estimates are fused by
        inverse variance, and the fused 1-sigma is returned, unless they disagree by more than 3 combined sigmas
        (an oblique camera: then the pose alone); without a plausible pose, ``fallback`` and that 1-sigma.

        A pose's 1-sigma also holds ``focal_rel_sigma`` x its nadir's distance from the ground point of the
        principal point (a focal length off by 5 % moves an oblique camera's nadir by ~5 % of h tan(tilt)).
        """
        cfg = self.config
        t = tile.affine
        cx, cy = t.c + t.a * tile.width / 2.0, t.f + t.e * tile.height / 2.0  # local origin: the tile centre
        to_local = np.array([[t.a, t.b, t.c - cx], [t.d, t.e, t.f - cy], [0.0, 0.0, 1.0]])
        unit_m = self.gsd_m / math.hypot(t.a, t.d)  # metres per map unit along the ground

        max_tilt = cfg.pose_max_tilt_deg if attitude_known else cfg.pose_max_tilt_unknown_deg

        def nadir_of(h_local: np.ndarray) -> tuple[np.ndarray, Any] | None:
            pose = pose_from_homography(h_local, camera)
            if pose is None or pose.tilt_deg > max_tilt:
                return None
            if altitude_m:
                lo, hi = cfg.pose_height_ratio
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
            tau = self.tilt_sigma_px(h_orig_to_tile, (camera.width, camera.height), camera, height_m)
            if full is None or not np.all(np.isfinite(fallback)):
                return (fallback, tau) if full is None else (full[0], tau)
            sigma = self.pose_nadir_sigma_px(inliers, to_local, nadir_of, full[0]) if inliers is not None else None
            if sigma is None or not math.isfinite(sigma) or cfg.pose_bootstrap <= 0:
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
            if inliers is None or cfg.pose_bootstrap <= 0:
                return float("nan")
            return self.pose_nadir_sigma_px(inliers, to_local, nadir_of, nadir)

        if not np.all(np.isfinite(fallback)):
            sigma = own_sigma()
            return nadir, float("nan") if sigma is None else with_focal_error(nadir, sigma)
        shift_px = float(np.hypot(*(nadir - fallback)))
        # where the recorded attitude agrees with the image (within the pose's own noise), keep it
        if shift_px * self.gsd_m <= pose.height * unit_m * math.tan(math.radians(cfg.pose_min_shift_deg)):
            return fallback, 0.0
        sigma = own_sigma()
        if sigma is None or shift_px <= cfg.pose_min_sigmas * sigma:
            return fallback, 0.0
        return nadir, with_focal_error(nadir, sigma)

    def pose_nadir_sigma_px(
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
        dev = []
        for pick in half_samples(dst, self.config.pose_bootstrap):
            h_b, _ = cv2.findHomography(src[pick], dst[pick], 0)
            got = nadir_of(to_local @ h_b) if h_b is not None else None
            if got is None:
                return None  # a half of the inliers already gives an implausible pose: not trustworthy
            dev.append(float(np.sum((got[0] - nadir) ** 2)))
        return self.config.pose_sigma_factor * math.sqrt(float(np.mean(dev)))

    @staticmethod
    def self_calibrated(h_orig_to_tile: np.ndarray, tile: TileRecord, size: tuple[int, int]) -> CameraModel | None:
        """The photo's camera with the focal length the homography implies (square pixels, centred principal
        point), or None where the view is too close to nadir to tell (then the tilt is small anyway)."""
        t = tile.affine
        to_map = np.array([[t.a, t.b, 0.0], [t.d, t.e, 0.0], [0.0, 0.0, 1.0]])  # metric, up to scale
        f = focal_from_homography(to_map @ h_orig_to_tile, *size)
        return None if f is None else CameraModel(size[0], size[1], f, f, size[0] / 2.0, size[1] / 2.0)

    def tilt_sigma_px(
        self, h_orig_to_tile: np.ndarray, size: tuple[int, int], camera: CameraModel | None, height_m: float | None
    ) -> float:
        """1-sigma (tile px) of the nadir of a camera assumed straight down whose attitude is not recorded:
        height x tan(``assumed_tilt_deg``), widened by the tilt the homography's perspective shows
        (:func:`wildnav.pose.perspective_tilt_deg`, with the camera's focal length or one from
        ``assumed_hfov_deg``): an oblique photo whose pose could not be resolved is not reported as if it
        were straight down. The height is the recorded one, else the focal length x the ground size of a photo
        pixel, else the photo's ground width over 2 tan(``assumed_hfov_deg`` / 2)."""
        w, h = size
        centre = np.array([[w / 2.0, h / 2.0], [w / 2.0 + 1.0, h / 2.0], [w / 2.0, h / 2.0 + 1.0]])
        q = project(h_orig_to_tile, centre)
        a, b = q[1] - q[0], q[2] - q[0]
        px_m = math.sqrt(abs(float(a[0] * b[1] - a[1] * b[0]))) * self.gsd_m  # m per photo px
        assumed_f = w / (2.0 * math.tan(math.radians(self.config.assumed_hfov_deg) / 2.0))
        focal = camera.fx if camera is not None else assumed_f
        if not height_m or not math.isfinite(height_m):
            height_m = focal * px_m
        seen = perspective_tilt_deg(h_orig_to_tile, w, h, focal) or 0.0
        tan_tilt = math.hypot(math.tan(math.radians(self.config.assumed_tilt_deg)), math.tan(math.radians(seen)))
        sigma_m = height_m * tan_tilt
        return sigma_m / self.gsd_m if math.isfinite(sigma_m) else 0.0
