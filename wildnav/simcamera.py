"""A camera in a simulator: ``wildnav run --camera sim:RASTER --mavlink URL`` photographs SITL's true pose.

:class:`SimCamera` is a frame source like :class:`wildnav.framesource.FrameGrabber` (same ``start``, ``stop``,
``newest``, counters), for ArduPilot SITL on the other end of the MAVLink link:

* the vehicle's true position and attitude come from ``SIMSTATE`` (SITL's simulation state; requested on the
  link at :data:`SIMSTATE_HZ`). ``SIMSTATE`` has no altitude: the height above the ground is SITL's
  barometric ``GLOBAL_POSITION_INT.relative_alt`` (the ground of a map is flat at the home altitude);
* each frame is rendered at that pose over ``RASTER`` (a GeoTIFF or a map folder) by
  :func:`wildnav.simulate.render_view`: a camera fixed to the airframe (``mount="fixed"``: looking down, top
  edge forward, tilted with the vehicle as :func:`wildnav.telemetry.fill_metadata` models it) or gimballed
  at nadir, then changed photometrically (``photometric``: ``none``, ``mild``, ``strong``; one draw per frame);
* a frame is stamped with the arrival time of its ``SIMSTATE`` (its capture time).

Only the renderer sees the truth: the frame goes to the localizer as pixels and a capture time, and its pose
is filled from the autopilot's telemetry, exactly as for a real camera.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from wildnav.camera import FULL_FRAME_DIAGONAL_MM, CameraModel
from wildnav.errors import InvalidInputError
from wildnav.framesource import Frame
from wildnav.photometric import LEVELS, apply_photometric, draw_params
from wildnav.telemetry import MOUNTS, Telemetry

if TYPE_CHECKING:  # the renderer is imported when a simulated camera starts, not with `wildnav run`
    from wildnav.simulate import GeoSource

log = logging.getLogger(__name__)
PREFIX = "sim:"
SIMSTATE_HZ = 10.0
DEFAULT_SIZE = (1024, 768)  # px, the demo's photos (H20T wide camera at 1024 px)


def is_sim_source(text: str | None) -> bool:
    return bool(text) and str(text).startswith(PREFIX)


@dataclass(frozen=True)
class TruePose:
    """SITL's true state at a wall time: position (WGS84) and attitude in degrees (yaw clockwise from north)."""

    t: float
    lat: float
    lon: float
    roll_deg: float
    pitch_deg: float
    yaw_deg: float


def camera_from_spec(spec: dict[str, float], size: tuple[int, int]) -> CameraModel:
    """The pinhole model of a ``--camera-model`` spec (:func:`wildnav.framesource.load_camera_spec`) at ``size``."""
    w, h = size
    if "focal_35mm" in spec:
        fov = math.degrees(2.0 * math.atan(FULL_FRAME_DIAGONAL_MM / (2.0 * spec["focal_35mm"])))
        return CameraModel.from_diagonal_fov(w, h, fov)
    f_px = spec["focal_length_mm"] * w / spec["sensor_width_mm"]
    return CameraModel(w, h, f_px, f_px, w / 2.0, h / 2.0)


class SimCamera:
    """Frames rendered at SITL's true pose (see module docstring); fed by :meth:`on_message` from the link."""

    def __init__(self, source: str, camera: CameraModel, telemetry: Telemetry, *, mount: str = "fixed",
                 photometric: str = "mild", seed: int = 0) -> None:  # fmt: skip
        raster = source[len(PREFIX):] if source.startswith(PREFIX) else source
        if not raster or not Path(raster).exists():
            raise InvalidInputError(f"--camera {source}: {raster or 'RASTER'} does not exist (give sim:RASTER, a "
                                    "GeoTIFF or a map folder)")  # fmt: skip
        if mount not in MOUNTS:
            raise InvalidInputError(f"--mount must be one of {', '.join(MOUNTS)}, got {mount!r}")
        if photometric not in LEVELS:
            raise InvalidInputError(f"photometric level must be one of {', '.join(LEVELS)}, got {photometric!r}")
        self.source, self.raster = source, Path(raster)
        self.camera, self.telemetry, self.mount = camera, telemetry, mount
        self.photometric, self.seed = photometric, seed
        self.frames_read = 0
        self.frames_taken = 0
        self.render_s = 0.0
        self._geo: GeoSource | None = None
        self._geo_odometry: GeoSource | None = None  # its own datasets: rasterio's are not shared across threads
        self._pose: TruePose | None = None
        self._used: float | None = None  # the time of the pose of the last frame
        self._cond = threading.Condition()
        self._stopped = False

    # -- frame-source interface (as FrameGrabber) ------------------------------------------------------------
    def start(self) -> SimCamera:
        from wildnav.simulate import GeoSource

        self._geo = GeoSource(self.raster)
        return self

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify_all()
        for geo in (self._geo, self._geo_odometry):
            if geo is not None:
                geo.close()
        self._geo = self._geo_odometry = None

    def __enter__(self) -> SimCamera:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def finished(self) -> bool:
        return self._stopped

    def on_message(self, msg: Any) -> None:
        """The link's message hook: keeps the newest ``SIMSTATE``."""
        if msg.get_type() != "SIMSTATE":
            return
        pose = TruePose(time.time(), msg.lat / 1e7, msg.lng / 1e7, math.degrees(msg.roll), math.degrees(msg.pitch),
                        math.degrees(msg.yaw) % 360.0)  # fmt: skip
        with self._cond:
            self._pose = pose
            self.frames_read += 1
            self._cond.notify_all()

    def newest(self, after: int, timeout_s: float) -> Frame | None:
        """A frame rendered at the newest true pose not yet photographed (None when none came in ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._pose is None or self._pose.t == self._used or self._pose.lat == 0.0:
                left = deadline - time.monotonic()
                if left <= 0 or self._stopped:
                    return None
                self._cond.wait(left)
            pose = self._pose
            self._used = pose.t
        image = self.render(pose)
        if image is None:
            return None
        self.frames_taken += 1
        mono = time.monotonic() - (time.time() - pose.t)
        return Frame(self.frames_taken, image, pose.t, mono)

    def odometry_frame(self, width: int) -> tuple[float, np.ndarray] | None:
        """The newest true pose's frame, grey, ``width`` px wide, for :mod:`wildnav.odometry` (the pose is not
        marked as photographed; no photometric change: two frames a fraction of a second apart look alike)."""
        with self._cond:
            pose = self._pose
        if pose is None or pose.lat == 0.0:
            return None
        with self._cond:
            if self._stopped:
                return None
            if self._geo_odometry is None:
                from wildnav.simulate import GeoSource

                self._geo_odometry = GeoSource(self.raster)
        camera = self.camera.scaled(width / self.camera.width)
        image = self.render(pose, camera=camera, photometric="none", geo=self._geo_odometry)
        if image is None:
            return None
        return pose.t, cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)

    # -- rendering ----------------------------------------------------------------------------------------------
    def render(self, pose: TruePose, *, camera: CameraModel | None = None,
               photometric: str | None = None, geo: GeoSource | None = None) -> np.ndarray | None:  # fmt: skip
        """The photo at ``pose`` (None while the height is unknown or the camera sees above the horizon);
        ``camera``, ``photometric`` and ``geo`` (the imagery) default to the camera's own."""
        from wildnav.simulate import ViewPose, render_view

        odometry = geo is not None  # its frames' time is not the localizer's (render_s)
        geo = geo or self._geo
        if geo is None:
            raise RuntimeError("SimCamera.start() was not called")
        h = self.telemetry.at("relative_alt", pose.t)
        if h is None or h[0] < 2.0:
            return None
        if self.mount == "fixed":  # the convention of wildnav.telemetry.fill_metadata
            view = ViewPose(pose.lon, pose.lat, h[0], pose.yaw_deg, -90.0 + pose.pitch_deg, -pose.roll_deg)
        else:
            view = ViewPose(pose.lon, pose.lat, h[0], pose.yaw_deg, -90.0, 0.0)
        t0 = time.perf_counter()
        try:
            rendered = render_view(geo, camera or self.camera, view)
        except InvalidInputError as exc:
            log.debug("sim camera: %s", exc)
            return None
        image = rendered.image
        level = self.photometric if photometric is None else photometric
        if level != "none":
            rng = np.random.default_rng([self.seed, self.frames_taken, 11])
            image = apply_photometric(image, draw_params(level, rng), rendered.valid)
        if not odometry:
            self.render_s += time.perf_counter() - t0
        return image
