"""Tracking along a flight: a constant-velocity Kalman filter over the fixes, with a Mahalanobis gate.

State ``(east, north, v_east, v_north)`` in local metres (azimuthal-equidistant, centred on the first fix,
via pyproj). Motion: constant velocity driven by white acceleration of 1-sigma ``accel_sigma_mps2``.
Measurement: the fix's position with 1-sigma ``max(sigma_m, sigma_floor_m)`` per axis. A fix whose squared
Mahalanobis distance to the prediction exceeds ``gate_chi2`` (chi-square, 2 degrees of freedom; 13.8 is
the 99.9 % point) is rejected: the caller reports it as ``no_fix:rejected_by_track``. After
``max_rejections`` rejections in a row the track restarts from the latest fixes (the earlier track is
assumed wrong, e.g. it was started by a wrong fix).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from pyproj import Transformer

from wildnav.accuracy import result_sigma_m
from wildnav.errors import WildnavError
from wildnav.geo import local_transformer
from wildnav.localize import Prior
from wildnav.metadata import read_photo_metadata
from wildnav.prior import SearchPlanner

log = logging.getLogger(__name__)

REJECTED_BY_TRACK = "no_fix:rejected_by_track"


@dataclass(frozen=True)
class TrackUpdate:
    """What the track made of one fix."""

    accepted: bool
    speed_mps: float | None  # after this fix (None until the track has two fixes)
    course_deg: float | None  # degrees clockwise from north
    mahalanobis2: float | None  # squared Mahalanobis distance to the prediction (None: nothing predicted)
    restarted: bool = False


@dataclass
class Track:
    """A constant-velocity Kalman filter over fixes (see module docstring)."""

    max_speed_mps: float = 25.0
    accel_sigma_mps2: float = 2.0
    sigma_floor_m: float = 3.0
    gate_chi2: float = 13.8
    max_rejections: int = 3
    photo_interval_s: float = 2.0
    time_resolution_s: float = 1.0
    _proj: Transformer | None = None
    _x: np.ndarray | None = None
    _p: np.ndarray | None = None
    _t: float = 0.0
    _n: int = 0
    _rejected: list[tuple[np.ndarray, float, float]] = field(default_factory=list)

    def _enu(self, lat: float, lon: float) -> np.ndarray:
        if self._proj is None:
            self._proj = local_transformer(lat, lon)
        e, n = self._proj.transform(lon, lat)
        return np.array([float(e), float(n)])

    def _start(self, z: np.ndarray, t: float, r: float, velocity: np.ndarray | None = None) -> None:
        v_sigma = self.max_speed_mps / 3.0
        self._x = np.array([z[0], z[1], 0.0, 0.0])
        self._p = np.diag([r, r, v_sigma**2, v_sigma**2])
        if velocity is not None:
            self._x[2:] = velocity
            self._p[2:, 2:] = np.eye(2) * (2.0 * r / max(self.photo_interval_s, 1e-3) ** 2 + self.accel_sigma_mps2**2)
        self._t = t
        self._n = 1 if velocity is None else 2
        self._rejected.clear()

    def _predict(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        assert self._x is not None and self._p is not None
        dt = max(self.time_resolution_s, t - self._t)  # EXIF times have 1 s resolution: never trust a smaller gap
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        q = self.accel_sigma_mps2**2
        q1 = np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]) * q
        qm = np.zeros((4, 4))
        qm[np.ix_([0, 2], [0, 2])] = q1
        qm[np.ix_([1, 3], [1, 3])] = q1
        return f @ self._x, f @ self._p @ f.T + qm

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Predicted local (east, north) and its 2x2 covariance at ``t``; None before the first fix."""
        if self._x is None:
            return None
        x, p = self._predict(t)
        return x[:2], p[:2, :2]

    def predicted_lonlat(self, t: float) -> tuple[float, float, float] | None:
        """``(lat, lon, sigma_m)`` predicted at ``t`` once a velocity is known (two fixes); else None. The sigma
        is that of the gate's innovation (the prediction's larger axis and the fix floor ``sigma_floor_m``)."""
        if self._x is None or self._n < 2 or self._proj is None:
            return None
        x, p = self._predict(t)
        lon, lat = self._proj.transform(x[0], x[1], direction="INVERSE")
        var = max(float(np.linalg.eigvalsh(p[:2, :2])[-1]), 0.0) + self.sigma_floor_m**2  # as the gate's S
        return float(lat), float(lon), math.sqrt(var)

    def _velocity(self) -> tuple[float | None, float | None]:
        if self._x is None or self._n < 2:
            return None, None
        ve, vn = float(self._x[2]), float(self._x[3])
        return math.hypot(ve, vn), math.degrees(math.atan2(ve, vn)) % 360.0

    def update(self, lat: float, lon: float, t: float | None = None, sigma_m: float | None = None) -> TrackUpdate:
        """Gate and (when accepted) fuse a fix at ``t`` seconds with 1-sigma ``sigma_m`` metres."""
        t = t if t is not None else self._t + self.photo_interval_s
        z = self._enu(lat, lon)
        r = max(sigma_m or 0.0, self.sigma_floor_m) ** 2
        if self._x is None:
            self._start(z, t, r)
            return TrackUpdate(True, None, None, None)
        x, p = self._predict(t)
        s = p[:2, :2] + np.eye(2) * r
        y = z - x[:2]
        d2 = float(y @ np.linalg.solve(s, y))
        if d2 > self.gate_chi2:
            self._rejected.append((z, t, r))
            if len(self._rejected) >= self.max_rejections and self._consistent(self._rejected[-2:]):
                (z0, t0, _), (z1, t1, r1) = self._rejected[-2:]
                self._start(z1, t1, r1, velocity=(z1 - z0) / max(t1 - t0, 1e-3))
                speed, course = self._velocity()
                return TrackUpdate(False, speed, course, d2, restarted=True)
            speed, course = self._velocity()
            return TrackUpdate(False, speed, course, d2)
        k = p[:, :2] @ np.linalg.inv(s)
        self._x = x + k @ y
        self._p = (np.eye(4) - k @ np.eye(2, 4)) @ p
        self._t = t
        self._n += 1
        self._rejected.clear()
        speed, course = self._velocity()
        return TrackUpdate(True, speed, course, d2)

    def _consistent(self, fixes: list[tuple[np.ndarray, float, float]]) -> bool:
        (z0, t0, r0), (z1, t1, r1) = fixes
        reach = self.max_speed_mps * max(t1 - t0, 0.0) + 3.0 * math.sqrt(r0 + r1)
        return float(np.linalg.norm(z1 - z0)) <= reach

    @property
    def started(self) -> bool:
        return self._x is not None


@dataclass
class FlightTracker:
    """Wraps the per-photo loop of a flight: the search disc for each photo, and the track gate on each result.

    ``prior_for(t)`` gives the disc to search (``None``: cold start over the whole map); ``process(result, t)``
    gates a fix through the :class:`Track` (a rejected fix becomes ``no_fix:rejected_by_track`` with its raw
    estimate kept in ``guess_latitude``/``guess_longitude``), attaches ``sigma_m``, ``speed_mps`` and
    ``course_deg`` to ``result.extra`` and feeds the search planner.
    """

    gsd_m: float
    track: bool = True
    max_speed_mps: float = 25.0
    max_misses: int = 3
    prior: Prior | None = None
    use_fixes_as_prior: bool = True
    time_resolution_s: float = 1.0  # of the capture times (EXIF: 1 s; live frames stamped on arrival: finer)
    origin: tuple[float, float] | None = None  # (lat, lon) of the track's local frame (default: the first fix)
    _planner: SearchPlanner | None = None
    _track: Track | None = None
    _last_t: float | None = None

    def __post_init__(self) -> None:
        self._planner = SearchPlanner(max_speed_mps=self.max_speed_mps, max_misses=self.max_misses, prior=self.prior)
        self._track = self._new_track()

    def _new_track(self) -> Track:
        track = Track(max_speed_mps=self.max_speed_mps, time_resolution_s=self.time_resolution_s)
        if self.origin is not None:  # made now, not on the first fix's latency
            track._proj = local_transformer(*self.origin)
        return track

    def prior_for(self, t: float | None) -> Prior | None:
        assert self._planner is not None
        if not self.use_fixes_as_prior:
            return self.prior
        return self._planner.region(t)

    def prediction(self, t: float | None) -> tuple[float, float, float] | None:
        """The track's predicted ``(lat, lon, sigma_m)`` at ``t`` (:meth:`Track.predicted_lonlat`), once the track
        knows a velocity (two accepted fixes); else None."""
        assert self._track is not None
        if t is None or not self.track or not self.use_fixes_as_prior:
            return None
        return self._track.predicted_lonlat(t)

    def process(self, result: Any, t: float | None) -> Any:

        assert self._planner is not None and self._track is not None
        sigma = result_sigma_m(result, self.gsd_m)
        result.extra["sigma_m"] = sigma
        if t is None:  # no capture time: the photo cannot be placed on the flight's time line; not tracked
            return result
        if self._last_t is not None and t < self._last_t:
            log.warning("photo %s was taken before the previous one: track restarted", result.filename)
            self._track = self._new_track()
        self._last_t = t
        if result.status != "fix" or result.latitude is None:
            self._planner.record_miss(t)
            return result
        if self.track:
            upd = self._track.update(result.latitude, result.longitude, t, sigma)
            result.extra["speed_mps"], result.extra["course_deg"] = upd.speed_mps, upd.course_deg
            result.extra["track_mahalanobis2"] = upd.mahalanobis2
            if not upd.accepted:
                result.status = REJECTED_BY_TRACK
                result.guess_latitude, result.guess_longitude = result.latitude, result.longitude
                result.latitude = result.longitude = None
                self._planner.record_miss(t)
                return result
        self._planner.record_fix(result.latitude, result.longitude, t, sigma or 0.0)
        return result


def capture_seconds(path: str | Path) -> float | None:
    """The photo's capture time (EXIF DateTimeOriginal) as POSIX seconds, or None when unknown/unreadable."""

    try:
        dt = read_photo_metadata(path).datetime_original
    except (WildnavError, OSError, ValueError):
        return None
    return dt.timestamp() if dt is not None else None


def prior_disc(tracker: FlightTracker | None, t: float | None, fallback: Any = None) -> Any:
    """The localizer's ``Prior`` for the next photo: the tracker's search disc (with the track's prediction
    when it has one), else ``fallback``."""
    if tracker is None or t is None:
        return fallback
    disc = tracker.prior_for(t)
    if disc is None:
        return None

    return replace(disc, predicted=tracker.prediction(t))
