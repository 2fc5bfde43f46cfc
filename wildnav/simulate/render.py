"""A pinhole camera's photo at a pose, rendered from a :class:`~wildnav.simulate.source.GeoSource`."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from pyproj import CRS

from wildnav.camera import CameraModel, CameraPose, image_to_ground
from wildnav.errors import InvalidInputError
from wildnav.geo import WGS84, transformer
from wildnav.simulate.source import GeoSource

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ViewPose:
    """A camera over the ground: position in WGS84, height above the ground, attitude (see wildnav.camera)."""

    lon: float
    lat: float
    altitude_m: float
    heading_deg: float = 0.0
    pitch_deg: float = -90.0
    roll_deg: float = 0.0

    def camera_pose(self) -> CameraPose:
        """The pose in the view's local frame (:func:`local_crs`), whose origin is the nadir point."""
        return CameraPose(0.0, 0.0, self.altitude_m, self.heading_deg, self.pitch_deg, self.roll_deg)


def local_crs(lon: float, lat: float) -> CRS:
    """The metric ENU-like frame of a view: azimuthal equidistant centred on ``(lon, lat)``."""
    return CRS.from_proj4(f"+proj=aeqd +lat_0={lat:.10f} +lon_0={lon:.10f} +datum=WGS84 +units=m +no_defs")


@dataclass
class RenderedView:
    image: np.ndarray  # HxWx3 uint8 RGB
    valid: np.ndarray  # HxW bool: pixels that saw the source
    gsd_m: float  # ground metres per photo pixel at the nadir
    center_lonlat: tuple[float, float]  # ground point seen by the image centre
    fit_residual_px: float  # max error of the fitted homography on the exact grid, in source pixels


def photo_pixels_to_map(camera: CameraModel, view: ViewPose, crs: CRS, u: np.ndarray,
                        v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact map coordinates (in ``crs``) of the ground seen by photo pixels ``(u, v)``."""
    en = image_to_ground(camera, view.camera_pose(), u, v)
    return transformer(local_crs(view.lon, view.lat), crs).transform(en[:, 0], en[:, 1])


def render_view(source: GeoSource, camera: CameraModel, view: ViewPose, grid: int = 9) -> RenderedView:
    """Render the photo ``camera`` takes from ``view`` over ``source`` (flat ground)."""
    gu, gv = np.meshgrid(np.linspace(0, camera.width, grid), np.linspace(0, camera.height, grid))
    gu, gv = gu.ravel(), gv.ravel()
    mx, my = photo_pixels_to_map(camera, view, source.crs, gu, gv)
    mx, my = np.asarray(mx), np.asarray(my)
    if not (np.all(np.isfinite(mx)) and np.all(np.isfinite(my))):
        raise InvalidInputError(
            f"the view (pitch {view.pitch_deg}, roll {view.roll_deg}) sees above the horizon; keep it near nadir"
        )
    gsd = view.altitude_m / camera.fx
    decim = gsd / source.gsd_m
    decim = decim if decim > 1.2 else 1.0
    rgb, valid, t = source.read(mx, my, decim)
    # array index coordinates (pixel centres at integers) of the exact ground points
    inv = ~t
    ax = inv.a * mx + inv.b * my + inv.c - 0.5
    ay = inv.d * mx + inv.e * my + inv.f - 0.5
    src = np.column_stack([gu, gv]).astype(np.float64)
    dst = np.column_stack([ax, ay]).astype(np.float64)
    h, _ = cv2.findHomography(src, dst, 0)
    if h is None:
        raise InvalidInputError("degenerate view geometry")
    proj = cv2.perspectiveTransform(src[None], h)[0]
    residual = float(np.abs(proj - dst).max() * decim)
    shift = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]], float)  # output index -> photo pixel coordinate
    m = h @ shift
    size = (camera.width, camera.height)
    image = cv2.warpPerspective(rgb, m, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    vmask = cv2.warpPerspective(valid.astype(np.uint8), m, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    image[~vmask] = 0
    cx, cy = photo_pixels_to_map(camera, view, WGS84, np.array([camera.cx]), np.array([camera.cy]))
    return RenderedView(image, vmask, gsd, (float(np.ravel(cx)[0]), float(np.ravel(cy)[0])), residual)


# ---------------------------------------------------------------------------------------------------------
# Flight paths
# ---------------------------------------------------------------------------------------------------------


