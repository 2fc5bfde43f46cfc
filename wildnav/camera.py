"""Pinhole camera over flat ground: the geometry shared by the simulator and the localizer.

Frames
------
* World: local ENU metres (east, north, up); the ground is the plane ``up = 0``.
* Camera: x right, y down (image rows), z along the optical axis.
* Pixels: ``(u, v)`` with the origin at the top-left corner of the top-left pixel.

Attitude
--------
* ``heading_deg``: compass direction (degrees clockwise from north) that the *top edge* of a nadir
  photo faces. A photo with heading 90 has north on its left.
* ``pitch_deg``: gimbal pitch as DJI writes it: -90 is nadir; -80 tilts the optical axis 10 degrees
  forward, towards the photo's top edge.
* ``roll_deg``: positive tilts the optical axis towards the photo's right edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from wildnav.errors import InvalidInputError

FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of an undistorted pinhole camera, in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_diagonal_fov(cls, width: int, height: int, diagonal_fov_deg: float) -> CameraModel:
        """Square pixels, principal point at the centre, focal length from the diagonal field of view."""
        if not 1.0 < diagonal_fov_deg < 179.0:
            raise InvalidInputError(f"diagonal field of view must be in (1, 179) degrees, got {diagonal_fov_deg}")
        f = 0.5 * math.hypot(width, height) / math.tan(math.radians(diagonal_fov_deg) / 2.0)
        return cls(width, height, f, f, width / 2.0, height / 2.0)

    @classmethod
    def from_focal_35mm(cls, width: int, height: int, focal_35mm: float) -> CameraModel:
        """From the EXIF FocalLengthIn35mmFilm (diagonal-equivalent focal length)."""
        if focal_35mm <= 0:
            raise InvalidInputError(f"35 mm equivalent focal length must be positive, got {focal_35mm}")
        f = focal_35mm / FULL_FRAME_DIAGONAL_MM * math.hypot(width, height)
        return cls(width, height, f, f, width / 2.0, height / 2.0)

    @property
    def K(self) -> np.ndarray:  # noqa: N802 (standard notation)
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], float)

    @property
    def diagonal_fov_deg(self) -> float:
        return math.degrees(2 * math.atan(0.5 * math.hypot(self.width, self.height) / self.fx))

    def scaled(self, factor: float) -> CameraModel:
        """The same camera with its image resized by ``factor``."""
        return CameraModel(
            round(self.width * factor),
            round(self.height * factor),
            self.fx * factor,
            self.fy * factor,
            self.cx * factor,
            self.cy * factor,
        )

    def nadir_gsd_m(self, altitude_m: float) -> float:
        """Ground sampling distance (m/px) at the image centre of a nadir view from ``altitude_m``."""
        return altitude_m / self.fx


# Presets: the paper's DJI Zenmuse H20T wide camera (4:3, 82.9 deg diagonal FOV) and friends.
CAMERA_PRESETS: dict[str, tuple[int, int, float]] = {
    "h20t": (4056, 3040, 82.9),
    "h20t-small": (1024, 768, 82.9),
    "mavic3": (5280, 3956, 84.0),
    "phantom4": (5472, 3648, 84.0),
}


def camera_preset(name: str, width: int | None = None) -> CameraModel:
    """A named camera; ``width`` rescales it (keeping the aspect ratio and field of view)."""
    try:
        w, h, fov = CAMERA_PRESETS[name]
    except KeyError as exc:
        raise InvalidInputError(f"unknown camera preset {name!r}; choose from {sorted(CAMERA_PRESETS)}") from exc
    if width is not None:
        h = round(h * width / w)
        w = width
    return CameraModel.from_diagonal_fov(w, h, fov)


def rotation_world_from_camera(heading_deg: float, pitch_deg: float = -90.0, roll_deg: float = 0.0) -> np.ndarray:
    """3x3 rotation taking camera-frame vectors to ENU world vectors."""
    h = math.radians(heading_deg)
    # Nadir camera whose image top faces ``heading``: x -> right, y -> back (down the image), z -> down.
    right = np.array([math.cos(h), -math.sin(h), 0.0])
    up_img = np.array([math.sin(h), math.cos(h), 0.0])
    r_nadir = np.column_stack([right, -up_img, np.array([0.0, 0.0, -1.0])])
    t = math.radians(pitch_deg + 90.0)  # forward tilt away from nadir
    r = math.radians(roll_deg)
    rx = np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])
    ry = np.array([[math.cos(r), 0, math.sin(r)], [0, 1, 0], [-math.sin(r), 0, math.cos(r)]])
    return r_nadir @ rx @ ry


@dataclass(frozen=True)
class CameraPose:
    """Camera position in local ENU metres (``up`` = height above the flat ground) and attitude."""

    east: float
    north: float
    altitude_m: float
    heading_deg: float = 0.0
    pitch_deg: float = -90.0
    roll_deg: float = 0.0

    @property
    def R(self) -> np.ndarray:  # noqa: N802 (standard notation)
        return rotation_world_from_camera(self.heading_deg, self.pitch_deg, self.roll_deg)

    @property
    def center(self) -> np.ndarray:
        return np.array([self.east, self.north, self.altitude_m], float)


def ground_to_image(camera: CameraModel, pose: CameraPose, east: np.ndarray, north: np.ndarray) -> np.ndarray:
    """Project ground points (``up = 0``) into pixels; returns (N, 2) ``(u, v)``; NaN behind the camera."""
    pts = np.column_stack([np.ravel(east), np.ravel(north), np.zeros(np.size(east))])
    cam = (pts - pose.center) @ pose.R  # R^T (P - C) for each row
    with np.errstate(divide="ignore", invalid="ignore"):
        u = camera.fx * cam[:, 0] / cam[:, 2] + camera.cx
        v = camera.fy * cam[:, 1] / cam[:, 2] + camera.cy
    bad = cam[:, 2] <= 0
    u[bad] = np.nan
    v[bad] = np.nan
    return np.column_stack([u, v])


def image_to_ground(camera: CameraModel, pose: CameraPose, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Intersect the rays through pixels with the ground; returns (N, 2) ``(east, north)``; NaN above horizon."""
    rays = np.column_stack(
        [(np.ravel(u) - camera.cx) / camera.fx, (np.ravel(v) - camera.cy) / camera.fy, np.ones(np.size(u))]
    )
    d = rays @ pose.R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -pose.altitude_m / d[:, 2]
    s[d[:, 2] >= 0] = np.nan
    return np.column_stack([pose.east + s * d[:, 0], pose.north + s * d[:, 1]])


def homography_ground_to_image(camera: CameraModel, pose: CameraPose) -> np.ndarray:
    """3x3 homography mapping ground ``(east, north, 1)`` to image ``(u, v, 1)``."""
    rt = pose.R.T
    t = -rt @ pose.center
    m = np.column_stack([rt[:, 0], rt[:, 1], t])  # ground plane z = 0 drops the third column
    h = camera.K @ m
    return h / h[2, 2]


def nadir_pixel(camera: CameraModel, pitch_deg: float = -90.0, roll_deg: float = 0.0) -> tuple[float, float]:
    """Pixel ``(u, v)`` that sees the ground point straight below the camera (heading does not matter)."""
    r = rotation_world_from_camera(0.0, pitch_deg, roll_deg)
    down_cam = r.T @ np.array([0.0, 0.0, -1.0])
    if down_cam[2] <= 1e-9:
        raise InvalidInputError(f"the nadir is not in front of the camera (pitch {pitch_deg}, roll {roll_deg})")
    return (
        float(camera.fx * down_cam[0] / down_cam[2] + camera.cx),
        float(camera.fy * down_cam[1] / down_cam[2] + camera.cy),
    )


def footprint(camera: CameraModel, pose: CameraPose) -> np.ndarray:
    """Ground ``(east, north)`` of the four image corners (TL, TR, BR, BL), shape (4, 2)."""
    u = np.array([0, camera.width, camera.width, 0], float)
    v = np.array([0, 0, camera.height, camera.height], float)
    return image_to_ground(camera, pose, u, v)
