"""Test/bench helpers: render a drone view of a georeferenced raster from a known camera pose.

The view is the flat-ground pinhole projection of :mod:`wildnav.camera` (the same geometry the simulator
uses): ``H = homography_ground_to_image(camera, pose) @ raster_affine`` applied with ``cv2.warpPerspective``.
Poses are in the raster's projected CRS (metres), so the truth position is exact through pyproj.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import rasterio
from affine import Affine

from wildnav.camera import CameraModel, CameraPose, homography_ground_to_image
from wildnav.geo import LngLatBbox, to_lonlat

# the test world and its maps (see conftest.py)
WORLD_SIZE = (1000, 700)
GSD = 0.5
TILE = (320, 256)
MAP_FRACTION = 0.6


@dataclass
class Raster:
    rgb: np.ndarray
    transform: Affine
    crs: str

    @classmethod
    def open(cls, path: str | Path) -> Raster:
        with rasterio.open(path) as ds:
            rgb = np.ascontiguousarray(np.moveaxis(ds.read([1, 2, 3]), 0, -1))
            return cls(rgb, ds.transform, ds.crs.to_string())

    def center(self) -> tuple[float, float]:
        h, w = self.rgb.shape[:2]
        t = self.transform
        return t.c + t.a * w / 2, t.f + t.e * h / 2

    def xy(self, fx: float, fy: float) -> tuple[float, float]:
        """Map coordinates of the fractional position (fx, fy) of the raster (0..1 from the top-left)."""
        h, w = self.rgb.shape[:2]
        t = self.transform
        return t.c + t.a * w * fx, t.f + t.e * h * fy


def map_bbox(raster: Raster, fraction: float = MAP_FRACTION) -> LngLatBbox:
    """WGS84 bbox of the western ``fraction`` of the raster (inset by 2 px)."""
    h, w = raster.rgb.shape[:2]
    t = raster.transform
    xs = np.array([t.c + 2 * t.a, t.c + t.a * w * fraction])
    ys = np.array([t.f + t.e * (h - 2), t.f + 2 * t.e])
    lon, lat = to_lonlat(raster.crs, np.array([xs[0], xs[1], xs[0], xs[1]]), np.array([ys[0], ys[0], ys[1], ys[1]]))
    # inner box so that the map never asks for pixels outside the raster
    return LngLatBbox(
        float(np.max(lon[[0, 2]])), float(np.max(lat[[0, 1]])), float(np.min(lon[[1, 3]])), float(np.min(lat[[2, 3]]))
    )


def render_view(
    raster: Raster,
    camera: CameraModel,
    pose: CameraPose,
    *,
    brightness: float = 1.0,
    contrast: float = 1.0,
    gamma: float = 1.0,
    blur: float = 0.0,
    noise: float = 0.0,
    seed: int = 0,
) -> np.ndarray:
    """The RGB photo a camera at ``pose`` (east/north in the raster CRS) takes of the raster."""
    t = raster.transform
    a = np.array([[t.a, t.b, t.c], [t.d, t.e, t.f], [0, 0, 1]], float)
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]], float)  # OpenCV indexes pixel centres at integers
    h = np.linalg.inv(half) @ homography_ground_to_image(camera, pose) @ a @ half
    img = cv2.warpPerspective(
        raster.rgb, h, (camera.width, camera.height), flags=cv2.INTER_AREA, borderMode=cv2.BORDER_CONSTANT
    )
    out = img.astype(np.float32) / 255.0
    if gamma != 1.0:
        out = np.power(out, gamma)
    out = (out - 0.5) * contrast + 0.5
    out = out * brightness
    if blur > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur)
    if noise > 0:
        out = out + np.random.default_rng(seed).normal(0, noise, out.shape).astype(np.float32)
    return np.clip(out * 255.0 + 0.5, 0, 255).astype(np.uint8)


def truth_lonlat(raster: Raster, pose: CameraPose) -> tuple[float, float]:
    lon, lat = to_lonlat(raster.crs, pose.east, pose.north)
    return float(lon), float(lat)


DJI_XMP_TEMPLATE = (
    '<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?><x:xmpmeta xmlns:x="adobe:ns:meta/">'
    '<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
    '<rdf:Description rdf:about="" xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" '
    'drone-dji:RelativeAltitude="{alt:+.2f}" drone-dji:GimbalYawDegree="{yaw:+.2f}" '
    'drone-dji:GimbalPitchDegree="{pitch:+.2f}" drone-dji:GimbalRollDegree="{roll:+.2f}" '
    'drone-dji:FlightYawDegree="{yaw:+.2f}"/></rdf:RDF></x:xmpmeta><?xpacket end="w"?>'
)


def write_dji_jpeg(
    path: Path,
    rgb: np.ndarray,
    camera: CameraModel,
    pose: CameraPose | None,
    *,
    when: str | None = None,
    gps_lonlat: tuple[float, float] | None = None,
    heading: bool = True,
) -> Path:
    """Write ``rgb`` as a JPEG with EXIF (35 mm focal, time, GPS) and DJI XMP (altitude, gimbal attitude)."""
    from PIL import Image

    exif = Image.Exif()
    exif[271], exif[272] = "DJI", "SIM"
    sub = exif.get_ifd(0x8769)
    sub[41989] = round(camera.fx / np.hypot(camera.width, camera.height) * np.hypot(36, 24))
    if when:
        sub[36867] = when
    if gps_lonlat is not None:
        lon, lat = gps_lonlat

        def dms(v: float) -> tuple[float, float, float]:
            v = abs(v)
            d = int(v)
            m = int((v - d) * 60)
            return (float(d), float(m), (v - d - m / 60) * 3600)

        g = exif.get_ifd(0x8825)
        g[1], g[2], g[3], g[4] = ("N" if lat >= 0 else "S"), dms(lat), ("E" if lon >= 0 else "W"), dms(lon)
    kwargs = {"exif": exif.tobytes(), "quality": 92}
    if pose is not None:
        xmp = DJI_XMP_TEMPLATE.format(
            alt=pose.altitude_m, yaw=pose.heading_deg, pitch=pose.pitch_deg, roll=pose.roll_deg
        )
        if not heading:
            xmp = xmp.replace(f'drone-dji:GimbalYawDegree="{pose.heading_deg:+.2f}" ', "")
            xmp = xmp.replace(f'drone-dji:FlightYawDegree="{pose.heading_deg:+.2f}"', "")
        kwargs["xmp"] = xmp.encode()
    Image.fromarray(rgb).save(path, "JPEG", **kwargs)
    return path
