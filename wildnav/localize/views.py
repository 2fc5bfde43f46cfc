"""Views: the photo rotated north-up and scaled to the tile features' ground scale, ready for extraction.

With a heading the photo gets one rotation, else one per ``rotation_step_deg`` (none for a rotation-invariant
extractor). With an altitude and a focal length it gets one scale: one working pixel per feature pixel on the
ground (``gsd_factor`` 1), within the caps on the working side and the rotated canvas; else the scales
``unknown_scale_fractions`` (working long side over tile long side).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from wildnav.camera import CameraModel, CameraPose, footprint
from wildnav.features.base import Features
from wildnav.features.pyramid import canvas_scale_cap
from wildnav.localize.config import ViewConfig
from wildnav.mapformat import MapManifest
from wildnav.metadata import PhotoMetadata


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


def filter_border(features: Features, valid: np.ndarray, border_px: int) -> Features:
    """``features`` without the keypoints within ``border_px`` of the photo's edge in its view."""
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


def camera_for(meta: PhotoMetadata | None, w0: int, h0: int) -> CameraModel | None:
    """The intrinsics of a ``w0`` x ``h0`` photo from its metadata (rescaled when the metadata describes
    another size of the same image), or None without a focal length."""
    if meta is None:
        return None
    cam = meta.camera()
    if cam is None:
        return None
    if (cam.width, cam.height) != (w0, h0):
        cam = cam.scaled(w0 / cam.width)
    return cam


def ground_gsd_m(meta: PhotoMetadata | None, w0: int, h0: int) -> float | None:
    """Mean ground metres per pixel of a ``w0`` x ``h0`` photo (its footprint over its pixels, with the
    recorded attitude), or None without a focal length and an altitude."""
    cam = camera_for(meta, w0, h0)
    alt = meta.altitude_m if meta is not None else None
    if cam is None or alt is None or meta is None:
        return None
    fp = footprint(cam, CameraPose(0.0, 0.0, alt, 0.0, meta.camera_pitch_deg, meta.camera_roll_deg))
    if not np.all(np.isfinite(fp)):
        return cam.nadir_gsd_m(alt)
    area = 0.5 * abs(np.dot(fp[:, 0], np.roll(fp[:, 1], -1)) - np.dot(fp[:, 1], np.roll(fp[:, 0], -1)))
    return math.sqrt(area / (w0 * h0))


def feature_gsd_m(manifest: MapManifest, extractor: Any) -> float:
    """Ground size of one pixel of the image the tile features were detected in (metres).

    The extractor resizes a tile whose long side exceeds its ``max_side`` (ALIKED: 1400 px -> 800 px), so the
    photo is scaled to that coarser GSD: same scale on both sides, and a smaller photo to process.
    """
    max_side = int(getattr(extractor, "conf", {}).get("max_side", 0) or 0)
    long_tile = max(manifest.tile_width, manifest.tile_height)
    factor = long_tile / max_side if 0 < max_side < long_tile else 1.0
    return manifest.gsd_m * factor


@dataclass(frozen=True)
class ViewPlanner:
    """Plans the views of a photo for one map and one cache level."""

    config: ViewConfig
    feature_gsd_m: float  # ground size of a tile-feature pixel
    tile_gsd_m: float  # ground size of a tile pixel (the tile keypoints' unit)
    tile_long_side: int
    rotation_invariant: bool = False

    def plan(self, image: np.ndarray, meta: PhotoMetadata | None, rotations: Sequence[float] | None = None
             ) -> list[View]:  # fmt: skip
        """The rotated, scaled versions of ``image`` to extract features from; without a heading, ``rotations``
        (clockwise degrees) instead of the full search's when given."""
        cfg = self.config
        h0, w0 = image.shape[:2]
        heading = meta.heading_deg if meta is not None else None
        if heading is not None:
            rotations = [heading]
        elif rotations is not None and not self.rotation_invariant:
            rotations = [float(r) for r in rotations]
        elif self.rotation_invariant:
            rotations = [0.0]
        else:
            step = max(cfg.rotation_step_deg, 1.0)
            rotations = [float(r) for r in np.arange(0.0, 360.0 - 1e-9, step)]
        map_gsd = self.feature_gsd_m
        tile_px_per_feature_px = map_gsd / self.tile_gsd_m  # tile keypoints are in full tile pixels
        scales: list[tuple[float, float, bool]] = []  # (scale, expected tile px per work px, known)
        ground_gsd = ground_gsd_m(meta, w0, h0)
        if ground_gsd is not None:
            s = ground_gsd / (map_gsd * cfg.gsd_factor)
            s_used = min(s, cfg.max_work_side / max(w0, h0))
            scales.append((s_used, tile_px_per_feature_px * cfg.gsd_factor * s / s_used, True))
        else:
            for frac in cfg.unknown_scale_fractions:
                s = min(frac * self.tile_long_side / tile_px_per_feature_px, cfg.max_work_side) / max(w0, h0)
                scales.append((s, tile_px_per_feature_px, False))
        views = []
        for rot in rotations:
            for s, exp, known in scales:
                s_used = min(s, canvas_scale_cap(w0, h0, rot, cfg.max_work_pixels))
                views.append(make_view(image, rot, s_used, expected_scale=exp * s / s_used, scale_known=known))
        return views

    @property
    def decode_long_side(self) -> int:
        """The smallest long side a photo may be decoded at (JPEG DCT scaling): 1.5 x the longest working side
        the caps allow, so that the working image is still an area-averaged downscale."""
        side = float(self.config.max_work_side)
        if self.config.max_work_pixels > 0:
            side = min(side, math.sqrt(self.config.max_work_pixels * 16.0 / 9.0))  # widest common aspect, 0 deg
        return math.ceil(1.5 * side)


def extract_view(extractor: Any, view: View, border_px: int) -> Features:
    """Features of a view (stored in ``view.features``); keypoints near the rotated photo's border are dropped."""
    mask = None if view.valid.all() else view.valid > 0
    feats = extractor.extract(view.image, mask=mask)
    view.features = filter_border(feats, view.valid, border_px)
    return view.features
