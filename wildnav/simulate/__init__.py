"""Drone-flight simulator: photos rendered from a georeferenced raster (or a map folder) by a pinhole camera.

Geometry: each view has its own local metric frame, an azimuthal-equidistant projection centred on the
ground point under the camera (pyproj), in which :mod:`wildnav.camera` maps ground to pixels. A grid of
photo pixels is taken to the ground, through pyproj to the source's CRS and pixels, and a homography fitted
to those exact points warps only the window of the source under the footprint (read with rasterio at a
decimation matching the photo's ground resolution, so overviews are used) into the photo.

Photos are JPEGs with DJI EXIF + ``drone-dji`` XMP (:mod:`wildnav.exif_writer`); ``truth.csv`` beside them
holds the true pose. Everything is seeded: the same arguments give the same bytes.

Modules: :mod:`~wildnav.simulate.source` (what is rendered from), :mod:`~wildnav.simulate.render` (one view),
:mod:`~wildnav.simulate.paths` (where the views are), :mod:`~wildnav.simulate.flight` (a flight of photos).
"""

from wildnav.simulate.flight import (
    CAMERA_IDENTITY,
    FLIGHT_START,
    TRUTH_COLUMNS,
    TRUTH_NAME,
    SimulatedPhoto,
    read_truth,
    resolve_camera,
    simulate_flight,
    write_truth,
)
from wildnav.simulate.paths import PATH_KINDS, Waypoint, flyable_rect, footprint_radius_m, plan_path
from wildnav.simulate.render import RenderedView, ViewPose, local_crs, photo_pixels_to_map, render_view
from wildnav.simulate.source import GeoSource

__all__ = [
    "CAMERA_IDENTITY", "FLIGHT_START", "PATH_KINDS", "TRUTH_COLUMNS", "TRUTH_NAME", "GeoSource", "RenderedView",
    "SimulatedPhoto", "ViewPose", "Waypoint", "flyable_rect", "footprint_radius_m", "local_crs",
    "photo_pixels_to_map", "plan_path", "read_truth", "render_view", "resolve_camera", "simulate_flight",
    "write_truth",
]  # fmt: skip
