"""Autopilot telemetry matched to a photo's capture time, filling what the photo's metadata lacks.

Samples
-------
Each sample is stamped on the companion computer's wall clock (POSIX seconds). When a message carries the
autopilot's ``time_boot_ms``, the stamp is ``time_boot + offset`` where ``offset`` is the smallest
``arrival - time_boot`` seen (the transport delay drops out; the offset may drift upwards by 100 ppm to
follow the two clocks; an autopilot reboot resets it). Kinds kept (a bounded history each):

* ``attitude``: vehicle roll, pitch, yaw in degrees (MAVLink ``ATTITUDE``; yaw clockwise from north);
* ``relative_alt``: height above home in m (``GLOBAL_POSITION_INT.relative_alt``);
* ``alt_msl``: altitude above mean sea level in m (``GLOBAL_POSITION_INT.alt``; for ``GPS_INPUT.alt``);
* ``range``: a downward rangefinder in m (``DISTANCE_SENSOR`` with orientation ``PITCH_270``, in range);
* ``terrain``: height above terrain in m (``ALTITUDE.altitude_terrain`` when known);
* ``velocity``: the autopilot's own ground velocity north, east in m/s (``GLOBAL_POSITION_INT.vx, vy``: the
  :mod:`wildnav.gpsbridge` propagates a fix with it between photos).

The autopilot's clock (``SYSTEM_TIME.time_unix_usec``: GNSS time, or SITL's simulated clock) is kept as an
offset from the wall clock (:meth:`Telemetry.autopilot_time`): the GPS week and milliseconds of a
``GPS_INPUT`` follow it, so a simulator that runs faster or slower than real time still gets its own time.

Matching
--------
A value at time ``t`` is interpolated linearly between the two samples around ``t`` (yaw along the shorter
arc). It is only used when one of them is at most ``max_age_s`` from ``t``; past the newest sample (or before
the oldest) the nearest one is used when at most ``max_age_s`` away. Otherwise there is no value.

Filling
-------
:func:`fill_metadata` fills only what the photo's own metadata lacks: the heading (vehicle yaw), the camera
pitch/roll (from the vehicle attitude for a camera fixed to the airframe looking down, top edge forward:
camera pitch ``-90 + pitch``, camera roll ``-roll``; a gimballed camera is taken as nadir) and the height
above ground (rangefinder x cos(tilt), else height above terrain, else height above home). It says where each
came from: ``xmp`` (the photo's metadata), ``mavlink`` or ``none``.
"""

from __future__ import annotations

import bisect
import itertools
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, replace

from wildnav.metadata import PhotoMetadata

KINDS = ("attitude", "relative_alt", "alt_msl", "range", "terrain", "velocity")
SOURCES = ("xmp", "mavlink", "none")
MOUNTS = ("fixed", "gimbal")
DEFAULT_MAX_AGE_S = 1.0
HISTORY = 2048  # samples kept per kind (about 100 s of ATTITUDE at 20 Hz)
_DRIFT_PER_S = 1e-4  # how fast the boot-to-wall offset may grow (clock drift allowance)


@dataclass(frozen=True)
class Sources:
    """Where a photo's heading, attitude and height came from (``xmp``, ``mavlink`` or ``none``)."""

    heading: str = "none"
    attitude: str = "none"
    height: str = "none"

    def as_extra(self) -> dict[str, str]:
        return {"heading_source": self.heading, "attitude_source": self.attitude, "height_source": self.height}


class Telemetry:
    """Thread-safe, bounded time series of autopilot telemetry (see module docstring)."""

    def __init__(self, max_age_s: float = DEFAULT_MAX_AGE_S, history: int = HISTORY) -> None:
        self.max_age_s = max_age_s
        self._lock = threading.Lock()
        self._t: dict[str, deque[float]] = {k: deque(maxlen=history) for k in KINDS}
        self._v: dict[str, deque[tuple[float, ...]]] = {k: deque(maxlen=history) for k in KINDS}
        self._offset: float | None = None
        self._offset_at = 0.0
        self._last_boot = -1.0
        self._clock: tuple[float, float] | None = None  # (autopilot unix s, wall s) of the newest SYSTEM_TIME
        self.counts: dict[str, int] = dict.fromkeys(KINDS, 0)

    # -- writing -----------------------------------------------------------------------------------------------
    def stamp(self, time_boot_ms: int | None, arrival_s: float | None = None) -> float:
        """Wall-clock time of a message with the autopilot's ``time_boot_ms`` that arrived at ``arrival_s``."""
        arrival = time.time() if arrival_s is None else arrival_s
        if not time_boot_ms:
            return arrival
        boot = time_boot_ms / 1000.0
        with self._lock:
            if self._offset is None or boot < self._last_boot - 1.0:  # first sample, or the autopilot rebooted
                self._offset = arrival - boot
            else:
                self._offset = min(self._offset + _DRIFT_PER_S * max(arrival - self._offset_at, 0.0), arrival - boot)
            self._offset_at = arrival
            self._last_boot = boot
            return boot + self._offset

    def add(self, kind: str, t: float, *values: float) -> None:
        """Record a sample of ``kind`` at wall time ``t`` (out-of-order samples are inserted in place)."""
        if kind not in self._t:
            raise ValueError(f"unknown telemetry kind {kind!r}; choose from {KINDS}")
        if not all(math.isfinite(v) for v in values):
            return
        with self._lock:
            ts, vs = self._t[kind], self._v[kind]
            if ts and t < ts[-1]:
                if len(ts) == ts.maxlen:
                    ts.popleft()
                    vs.popleft()
                i = bisect.bisect_right(ts, t)
                ts.insert(i, t)
                vs.insert(i, tuple(values))
            else:
                ts.append(t)
                vs.append(tuple(values))
            self.counts[kind] += 1

    def set_autopilot_clock(self, unix_s: float, wall_s: float) -> None:
        """The autopilot's clock read ``unix_s`` at wall time ``wall_s`` (``SYSTEM_TIME``; 0 = not set: ignored)."""
        if unix_s > 0:
            with self._lock:
                self._clock = (unix_s, wall_s)

    def autopilot_time(self, wall_s: float) -> float:
        """The autopilot's clock at wall time ``wall_s`` (the wall clock itself until a ``SYSTEM_TIME`` set it)."""
        with self._lock:
            clock = self._clock
        return wall_s if clock is None else clock[0] + (wall_s - clock[1])

    def displacement(self, t0: float, t1: float) -> tuple[float, float] | None:
        """Metres north, east travelled from wall time ``t0`` to ``t1`` by the ``velocity`` samples (trapezoids;
        the first and last samples held to the ends); None when no sample is within ``max_age_s`` of the span."""
        if t1 <= t0:
            return (0.0, 0.0)
        with self._lock:
            ts, vs = list(self._t["velocity"]), list(self._v["velocity"])
        if not ts or ts[-1] < t0 - self.max_age_s or ts[0] > t1 + self.max_age_s:
            return None
        i, j = bisect.bisect_left(ts, t0), bisect.bisect_right(ts, t1)
        pts = [(t, v) for t, v in zip(ts[i:j], vs[i:j], strict=True)]
        before = vs[i - 1] if i > 0 else vs[0]
        after = vs[j] if j < len(ts) else vs[-1]
        pts = [(t0, pts[0][1] if pts else before), *pts, (t1, pts[-1][1] if pts else after)]
        n = e = 0.0
        for (ta, va), (tb, vb) in itertools.pairwise(pts):
            n += (va[0] + vb[0]) / 2.0 * (tb - ta)
            e += (va[1] + vb[1]) / 2.0 * (tb - ta)
        return (n, e)

    # -- reading -----------------------------------------------------------------------------------------------
    def latest(self, kind: str) -> tuple[float, tuple[float, ...]] | None:
        """The newest ``(t, values)`` of ``kind``, or None."""
        with self._lock:
            if not self._t[kind]:
                return None
            return self._t[kind][-1], self._v[kind][-1]

    def at(self, kind: str, t: float, max_age_s: float | None = None) -> tuple[float, ...] | None:
        """The value of ``kind`` at wall time ``t`` (interpolated; see module docstring), or None."""
        age = self.max_age_s if max_age_s is None else max_age_s
        with self._lock:
            ts, vs = self._t[kind], self._v[kind]
            if not ts:
                return None
            i = bisect.bisect_left(ts, t)
            if i == 0:
                return vs[0] if ts[0] - t <= age else None
            if i == len(ts):
                return vs[-1] if t - ts[-1] <= age else None
            t0, t1, v0, v1 = ts[i - 1], ts[i], vs[i - 1], vs[i]
        if min(t - t0, t1 - t) > age:
            return None
        w = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
        if kind == "attitude":  # roll, pitch, yaw: yaw along the shorter arc
            dyaw = (v1[2] - v0[2] + 180.0) % 360.0 - 180.0
            return (v0[0] + w * (v1[0] - v0[0]), v0[1] + w * (v1[1] - v0[1]), (v0[2] + w * dyaw) % 360.0)
        return tuple(a + w * (b - a) for a, b in zip(v0, v1, strict=True))

    def height_at(self, t: float, max_age_s: float | None = None) -> tuple[float, str] | None:
        """Height above ground at ``t`` and the message it came from (rangefinder, terrain, home), or None."""
        rng = self.at("range", t, max_age_s)
        if rng is not None:
            att = self.at("attitude", t, max_age_s)
            tilt = math.cos(math.radians(att[0])) * math.cos(math.radians(att[1])) if att else 1.0
            return rng[0] * tilt, "DISTANCE_SENSOR"
        terrain = self.at("terrain", t, max_age_s)
        if terrain is not None and terrain[0] > 0:
            return terrain[0], "ALTITUDE"
        rel = self.at("relative_alt", t, max_age_s)
        if rel is not None and rel[0] > 0:
            return rel[0], "GLOBAL_POSITION_INT"
        return None


def has_xmp_heading(meta: PhotoMetadata) -> bool:
    return meta.heading_deg is not None


def has_xmp_attitude(meta: PhotoMetadata) -> bool:
    return meta.gimbal_pitch_deg is not None or meta.sensefly_pitch_deg is not None


def fill_metadata(
    meta: PhotoMetadata, telemetry: Telemetry | None, t: float | None, *, mount: str = "fixed"
) -> tuple[PhotoMetadata, Sources]:
    """``meta`` with its missing heading / camera attitude / height filled from ``telemetry`` at wall time ``t``."""
    if mount not in MOUNTS:
        raise ValueError(f"camera mount must be one of {MOUNTS}, got {mount!r}")
    heading = "xmp" if has_xmp_heading(meta) else "none"
    attitude = "xmp" if has_xmp_attitude(meta) else "none"
    height = "xmp" if meta.altitude_m is not None else "none"
    if telemetry is None or t is None:
        return meta, Sources(heading, attitude, height)
    changes: dict[str, float] = {}
    att = telemetry.at("attitude", t) if heading == "none" or attitude == "none" else None
    if att is not None:
        roll, pitch, yaw = att
        if heading == "none":
            changes["flight_yaw_deg"] = yaw
            heading = "mavlink"
        if attitude == "none" and mount == "fixed":
            changes["gimbal_pitch_deg"] = -90.0 + pitch
            changes["gimbal_roll_deg"] = -roll
            attitude = "mavlink"
    if height == "none":
        h = telemetry.height_at(t)
        if h is not None:
            changes["relative_altitude_m"] = h[0]
            height = "mavlink"
    return (replace(meta, **changes) if changes else meta), Sources(heading, attitude, height)
