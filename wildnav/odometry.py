"""Visual odometry: the ground velocity from consecutive downward frames, no map needed.

Where the map cannot fix a photo (too low for its resolution on the way down, a blurred or unmapped patch),
the camera still sees the ground move. :func:`ground_velocity` tracks corners from one frame to the next
(Shi-Tomasi corners, pyramidal Lucas-Kanade, a forward-backward check), casts each tracked pixel's ray through
its frame's camera attitude onto flat ground at the frame's height above it (:func:`wildnav.camera.image_to_ground`),
and takes the camera's displacement as the robust mean of the points' ground shifts. The attitude comes from
the autopilot (so a rotation of the vehicle between frames is not mistaken for motion) and the height from its
rangefinder or barometer (:meth:`wildnav.telemetry.Telemetry.height_at`): the scale of the ground shift.

:class:`VisualOdometry` runs it in a thread at ``rate_hz`` on small grey frames of a :class:`OdometrySource`
(the simulator's camera or a live camera) and sends each velocity to the autopilot as MAVLink
``VISION_SPEED_ESTIMATE`` (north, east, down; ArduPilot: ``VISO_TYPE`` 1, an ``EK3_SRCn_VELXY`` of 6
(ExternalNav); docs/mavlink.md). The down component is not a camera measurement: it is the rate of the
height the frames were scaled with (so it agrees with the autopilot's own height sensor).
"""

from __future__ import annotations

import csv
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from wildnav.camera import CameraModel, CameraPose, image_to_ground
from wildnav.errors import InvalidInputError
from wildnav.telemetry import MOUNTS, Telemetry

log = logging.getLogger(__name__)

DEFAULT_RATE_HZ = 5.0
ATTITUDE_MAX_AGE_S = 0.15  # the ATTITUDE sample must be this close to a frame (the autopilot streams 20 Hz)
MAX_PAIR_PERIODS = 3.0  # two frames further apart than this many periods are not paired
CSV_COLUMNS = ("t_unix", "vn_mps", "ve_mps", "vd_mps", "sigma_mps", "tracks", "height_m", "dt_s")


@dataclass(frozen=True)
class OdometryConfig:
    """How frames are tracked (see module docstring)."""

    rate_hz: float = DEFAULT_RATE_HZ
    width: int = 320  # px: frames are tracked at this width (aspect kept)
    max_corners: int = 300
    min_tracks: int = 25  # fewer good tracks: no estimate
    max_fb_px: float = 0.7  # forward-backward tracking error a track may have
    min_contrast: float = 2.0  # grey levels: a corner's 21 px window must have this standard deviation (the
    # demo lake's noise is 1-1.5: bench/RESULTS.md "sitl", bench_odometry.py; 2 keeps every real-area velocity)
    attitude_sigma_deg: float = 0.1  # error of the attitude difference between two frames (timing, sampling)
    height_sigma: float = 0.03  # relative error of the height above the ground
    max_sigma_mps: float = 2.0  # a worse estimate is not sent

    def __post_init__(self) -> None:
        if not 0.5 <= self.rate_hz <= 30.0:
            raise InvalidInputError(f"--vo-rate must be in [0.5, 30] Hz (or 0: off), got {self.rate_hz:g}")


@dataclass(frozen=True)
class OdometryFrame:
    """One grey frame with the camera that took it and its pose (local ENU, nadir point at the origin)."""

    t: float  # wall clock (POSIX s)
    gray: np.ndarray  # (H, W) uint8
    camera: CameraModel  # at the frame's size
    pose: CameraPose  # east = north = 0; altitude_m: height above the ground


@dataclass(frozen=True)
class GroundVelocity:
    """The camera's ground velocity between two frames."""

    t: float  # wall clock: the middle of the two frames
    vn: float  # m/s north
    ve: float  # m/s east
    vd: float  # m/s down: the rate of the frames' heights (not measured by the camera)
    sigma_mps: float  # 1-sigma per axis
    tracks: int  # tracks that agreed
    height_m: float
    dt_s: float


def camera_pose(height_m: float, attitude: tuple[float, float, float], mount: str = "fixed") -> CameraPose:
    """The camera's pose at a vehicle attitude ``(roll, pitch, yaw)`` in degrees (wildnav.telemetry's convention:
    a fixed mount tilts with the vehicle, a gimbal holds the nadir)."""
    roll, pitch, yaw = attitude
    if mount == "fixed":
        return CameraPose(0.0, 0.0, height_m, yaw, -90.0 + pitch, -roll)
    return CameraPose(0.0, 0.0, height_m, yaw, -90.0, 0.0)


def ground_velocity(a: OdometryFrame, b: OdometryFrame, config: OdometryConfig | None = None) -> GroundVelocity | None:
    """The camera's ground velocity from frame ``a`` to the later frame ``b`` (None: too few tracks agree)."""
    c = config or OdometryConfig()
    dt = b.t - a.t
    if not dt > 1e-3 or a.gray.shape != b.gray.shape:
        return None
    p0 = cv2.goodFeaturesToTrack(a.gray, maxCorners=c.max_corners, qualityLevel=0.01, minDistance=8, blockSize=7)
    if p0 is not None:
        p0 = p0[_contrast_at(a.gray, p0.reshape(-1, 2)) >= c.min_contrast]
    if p0 is None or len(p0) < c.min_tracks:
        return None
    lk = {"winSize": (21, 21), "maxLevel": 3,
          "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}  # fmt: skip
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(a.gray, b.gray, p0, None, **lk)
    if p1 is None:
        return None
    back, st2, _ = cv2.calcOpticalFlowPyrLK(b.gray, a.gray, p1, None, **lk)
    fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < c.max_fb_px)
    if int(ok.sum()) < c.min_tracks:
        return None
    q0, q1 = p0.reshape(-1, 2)[ok].astype(float), p1.reshape(-1, 2)[ok].astype(float)
    g0 = image_to_ground(a.camera, a.pose, q0[:, 0], q0[:, 1])
    g1 = image_to_ground(b.camera, b.pose, q1[:, 0], q1[:, 1])
    moved = g0 - g1  # (east, north): a ground point seen at g0 from the first camera is at g1 from the second
    moved = moved[np.all(np.isfinite(moved), axis=1)]
    if len(moved) < c.min_tracks:
        return None
    med = np.median(moved, axis=0)
    dev = np.linalg.norm(moved - med, axis=1)
    scale = 1.4826 * float(np.median(dev)) + 1e-3
    keep = dev < 3.0 * scale + 0.02
    inl = moved[keep]
    if len(inl) < c.min_tracks:
        return None
    mean = inl.mean(axis=0)
    stat = float(inl.std(axis=0).max()) / math.sqrt(len(inl))  # m, per axis
    height = 0.5 * (a.pose.altitude_m + b.pose.altitude_m)
    rot = height * math.radians(c.attitude_sigma_deg)  # m: a ground shift from the attitude difference's error
    ve, vn = float(mean[0]) / dt, float(mean[1]) / dt
    sigma = math.sqrt((stat**2 + rot**2) / dt**2 + (c.height_sigma * math.hypot(vn, ve)) ** 2)
    vd = (a.pose.altitude_m - b.pose.altitude_m) / dt
    return GroundVelocity(0.5 * (a.t + b.t), vn, ve, vd, sigma, len(inl), height, dt)


def _contrast_at(gray: np.ndarray, pts: np.ndarray, win: int = 21) -> np.ndarray:
    """The standard deviation of the grey levels in the ``win`` px window around each point (N,)."""
    g = gray.astype(np.float32)
    mean = cv2.boxFilter(g, -1, (win, win))
    sq = cv2.boxFilter(g * g, -1, (win, win))
    std = np.sqrt(np.maximum(sq - mean * mean, 0.0))
    x = np.clip(np.round(pts[:, 0]).astype(int), 0, gray.shape[1] - 1)
    y = np.clip(np.round(pts[:, 1]).astype(int), 0, gray.shape[0] - 1)
    return std[y, x]


class OdometrySource(Protocol):
    """A camera :class:`VisualOdometry` can read: the time and grey pixels of its newest frame at ``width``."""

    def odometry_frame(self, width: int) -> tuple[float, np.ndarray] | None: ...


class VisualOdometry:
    """A thread: frames of ``source`` at ``config.rate_hz`` -> :func:`ground_velocity` -> ``send(velocity)``.

    ``camera_at(size)``: the camera model of a frame of that size. The attitude and height of each frame come
    from ``telemetry`` at the frame's time; a frame without them is skipped.
    ``csv_path``: every estimate is also written there (:data:`CSV_COLUMNS`), for the benchmarks.
    """

    def __init__(self, source: OdometrySource, camera_at: Callable[[tuple[int, int]], CameraModel],
                 telemetry: Telemetry, send: Callable[[GroundVelocity], object], *,
                 config: OdometryConfig | None = None, mount: str = "fixed",
                 csv_path: str | Path | None = None) -> None:  # fmt: skip
        if mount not in MOUNTS:
            raise InvalidInputError(f"--mount must be one of {', '.join(MOUNTS)}, got {mount!r}")
        self.source, self.camera_at, self.telemetry, self.send = source, camera_at, telemetry, send
        self.config, self.mount = config or OdometryConfig(), mount
        self.csv_path = Path(csv_path) if csv_path is not None else None
        self.estimates = 0
        self.failed = 0
        self._out: Any = None
        self._warned = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> VisualOdometry:
        """Open the CSV (a bad path is one clear error here, not a dead thread) and start the thread."""
        if self.csv_path is not None:
            try:
                self._out = self.csv_path.open("w", newline="")
            except OSError as exc:
                raise InvalidInputError(f"--vo-csv {self.csv_path}: cannot write it: {exc}") from exc
        self._thread = threading.Thread(target=self._run, name="visual-odometry", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
            self._thread = None

    def frame(self) -> OdometryFrame | None:
        """The source's newest frame with its pose from the telemetry, or None."""
        got = self.source.odometry_frame(self.config.width)
        if got is None:
            return None
        t, gray = got
        camera = self.camera_at((gray.shape[1], gray.shape[0]))
        att = self.telemetry.at("attitude", t, max_age_s=ATTITUDE_MAX_AGE_S)  # a stale attitude reads a turn as motion
        h = self.telemetry.height_at(t)
        if att is None or h is None or h[0] < 1.0:
            return None
        return OdometryFrame(t, gray, camera, camera_pose(h[0], att, self.mount))

    def step(self, previous: OdometryFrame | None) -> tuple[OdometryFrame | None, GroundVelocity | None]:
        """Take a frame and, with ``previous``, estimate the velocity: ``(frame, velocity or None)``."""
        cur = self.frame()
        if previous is not None and cur is not None and cur.t - previous.t > MAX_PAIR_PERIODS / self.config.rate_hz:
            previous = None  # frames were skipped: a velocity over the gap would be old news
        if cur is None or previous is None or cur.t <= previous.t:
            return cur if cur is not None else previous, None
        vel = ground_velocity(previous, cur, self.config)
        if vel is None or vel.sigma_mps > self.config.max_sigma_mps:
            self.failed += 1
            return cur, None
        return cur, vel

    def _run(self) -> None:
        period = 1.0 / self.config.rate_hz
        out = self._out
        writer = csv.writer(out) if out is not None else None
        if writer is not None:
            writer.writerow(CSV_COLUMNS)
        prev: OdometryFrame | None = None
        next_t = time.monotonic()
        try:
            while not self._stop.wait(max(0.0, next_t - time.monotonic())):
                next_t = max(next_t + period, time.monotonic())
                try:
                    prev, vel = self.step(prev)
                except Exception as exc:  # a bad frame must not end the odometry
                    (log.debug if self._warned else log.warning)("visual odometry: %s", exc)
                    self._warned = True
                    prev, vel = None, None
                if vel is None:
                    continue
                self.estimates += 1
                self.send(vel)
                if writer is not None and out is not None:
                    writer.writerow([f"{vel.t:.3f}", f"{vel.vn:.3f}", f"{vel.ve:.3f}", f"{vel.vd:.3f}",
                                     f"{vel.sigma_mps:.3f}", vel.tracks, f"{vel.height_m:.2f}",
                                     f"{vel.dt_s:.3f}"])  # fmt: skip
                    out.flush()
        finally:
            if out is not None:
                out.close()
