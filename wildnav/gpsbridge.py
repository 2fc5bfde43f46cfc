"""``GPS_INPUT`` at the autopilot's rate: the newest fix, propagated to the time of each message.

ArduPilot calls a MAVLink GPS healthy only when it updates every 215 ms or less (``AP_GPS::is_healthy``),
and its EKF wants a velocity with the position; wildnav fixes at 1-2 Hz. So between fixes a
:class:`GpsBridge` thread sends a fresh estimate every ``1 / rate_hz`` seconds:

* **position**: the newest fix moved by the ground travelled since the photo was taken. ``velocity="autopilot"``
  (the default) integrates the autopilot's own ground velocity (``GLOBAL_POSITION_INT.vx, vy``, see
  :meth:`wildnav.telemetry.Telemetry.displacement`); ``"track"`` uses the flight track's constant velocity at
  the fix (``speed_mps`` / ``course_deg`` of the result); ``"none"`` holds the position.
* **velocity fields** (``vn``, ``ve``): the flight track's velocity at the fix (flagged ignored until the
  track has one): a measurement independent of the autopilot. Sending the autopilot's own velocity back was
  measured in SITL to make the EKF trust its drifting velocity (3.5 m/s off after 30 s), reject the fixes as
  a glitch and trigger its failsafe (docs/mavlink.md).
* **accuracy**: ``horiz_accuracy = sqrt(k (sigma_m^2 + min_accuracy_m^2) + (velocity_sigma_mps * age)^2)``,
  ``age`` being the time since the photo's capture and ``k`` the count of messages sent from this fix so far
  (1 for the first), and ``hdop = horiz_accuracy / HDOP_UERE_M``; ``speed_accuracy = velocity_sigma_mps``.
  Every message from one fix carries that fix's error, but the EKF fuses each as a new measurement. ArduPilot's
  EKF3 weighs each by a decaying envelope of the reported accuracies (``readGpsData``: the peak, decayed with a
  5 s time constant, at most 100 m), so with ``m`` messages per fix it settles near ``sqrt(m)`` x the fix's
  accuracy and the ``m`` messages together weigh one fix. An EKF that takes each accuracy as sent weighs them
  ``sum(1/k)``: about 1.8 fixes for 3 messages. Without ``k`` (``repeat_inflation`` False), n repeats weigh n
  fixes (bench/RESULTS.md "sitl" measures both). So an estimate is never as trusted as the fix it came from,
  and it gets less trusted the older the fix is.
* **time**: each message is an estimate for ``lag_s`` before it is sent (ArduPilot takes a MAVLink GPS's
  position as ``GPSn_DELAY_MS`` old, 200 ms by default for a MAVLink GPS, so that is the default ``lag_s``),
  stamped on the autopilot's clock (:meth:`~wildnav.telemetry.Telemetry.autopilot_time`): a new estimate,
  never the old fix sent again.

Past ``max_coast_s`` without a fix (or before the first), the bridge sends ``fix_type`` 1 (NO_FIX, every
field ignored) with the ``report`` policy and nothing with ``silent``: the EKF then coasts on its inertial
navigation, and GPS_AUTO_SWITCH may fall back to another receiver.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

from pyproj import Geod

from wildnav.errors import InvalidInputError
from wildnav.mavlink import (
    FIX_3D,
    FIX_NONE,
    HDOP_UERE_M,
    IGNORE_ALL,
    IGNORE_ALT,
    IGNORE_SPEED_ACCURACY,
    IGNORE_VDOP,
    IGNORE_VEL_HORIZ,
    IGNORE_VEL_VERT,
    IGNORE_VERT_ACCURACY,
    SATELLITES_VISIBLE,
    MavlinkLink,
    degE7,
    gps_week_ms,
    yaw_cdeg,
)

log = logging.getLogger(__name__)
GEOD = Geod(ellps="WGS84")
VELOCITY_SOURCES = ("autopilot", "track", "none")
DEFAULT_RATE_HZ = 5.0  # ArduPilot: a MAVLink GPS is healthy at <= 215 ms between updates
# 1-sigma of the propagating velocity (m/s): how fast the accuracy grows with the age of the fix.
VELOCITY_SIGMA_MPS = {"autopilot": 0.3, "track": 1.0, "none": 3.0}
MAX_COAST_S = 30.0


@dataclass(frozen=True)
class BridgeConfig:
    """How fixes are fed to the autopilot between photos (see module docstring)."""

    rate_hz: float = DEFAULT_RATE_HZ
    velocity: str = "autopilot"
    velocity_sigma_mps: float | None = None  # None: VELOCITY_SIGMA_MPS of the source
    max_coast_s: float = MAX_COAST_S
    send_velocity: bool = False  # the track's velocity in vn/ve (see module docstring); False: flagged ignored
    min_accuracy_m: float = 1.0  # added in quadrature: what a fix's sigma leaves out in flight (attitude timing)
    lag_s: float = 0.2  # the autopilot takes each position as this old (ArduPilot: GPSn_DELAY_MS, 0 = 200 ms)
    repeat_inflation: bool = True  # the k-th message from one fix has sqrt(k) x its error (module docstring)

    def __post_init__(self) -> None:
        if self.velocity not in VELOCITY_SOURCES:
            raise InvalidInputError(f"--mavlink-velocity must be one of {', '.join(VELOCITY_SOURCES)}, "
                                    f"got {self.velocity!r}")  # fmt: skip
        if not 0.5 <= self.rate_hz <= 50.0:
            raise InvalidInputError(f"--mavlink-rate must be in [0.5, 50] Hz (or 0: one message per photo), "
                                    f"got {self.rate_hz:g}")  # fmt: skip

    @property
    def sigma_v(self) -> float:
        return VELOCITY_SIGMA_MPS[self.velocity] if self.velocity_sigma_mps is None else self.velocity_sigma_mps


@dataclass(frozen=True)
class Fix:
    """The newest fix the bridge propagates."""

    latitude: float
    longitude: float
    sigma_m: float
    heading_deg: float | None
    capture_s: float  # wall clock
    vn: float | None  # the track's velocity at the fix (m/s), for velocity="track"
    ve: float | None


class GpsBridge:
    """A thread that sends ``GPS_INPUT`` at ``config.rate_hz`` from the newest fix (see module docstring)."""

    def __init__(self, link: MavlinkLink, config: BridgeConfig | None = None, *, no_fix: str = "report") -> None:
        self.link, self.config, self.no_fix = link, config or BridgeConfig(), no_fix
        self.fix: Fix | None = None
        self.sent = 0
        self.sent_no_fix = 0
        self.repeats = 0  # messages sent from the newest fix
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> GpsBridge:
        self._thread = threading.Thread(target=self._run, name="gps-bridge", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def update(self, result: Any, capture_s: float) -> bool:
        """Take a localization result taken at wall time ``capture_s``; True when it became the newest fix."""
        if not result.is_fix or result.latitude is None or result.longitude is None:
            return False
        sigma = result.extra.get("sigma_m")
        sigma = float(sigma) if sigma is not None and math.isfinite(sigma) and sigma > 0 else 5.0
        speed, course = result.extra.get("speed_mps"), result.extra.get("course_deg")
        vn = ve = None
        if speed is not None and course is not None:
            vn, ve = speed * math.cos(math.radians(course)), speed * math.sin(math.radians(course))
        fix = Fix(float(result.latitude), float(result.longitude), sigma, result.heading_deg, capture_s, vn, ve)
        with self._lock:
            if self.fix is not None and capture_s < self.fix.capture_s:
                return False  # an older photo finished late: the newer fix stays
            self.fix = fix
            self.repeats = 0
        return True

    def estimate(self, now_s: float, repeat: int = 1) -> dict[str, Any] | None:
        """The ``GPS_INPUT`` fields for wall time ``now_s``, as the ``repeat``-th message from the newest fix: the
        propagated fix, NO_FIX, or None (send nothing)."""
        with self._lock:
            fix = self.fix
        return self._estimate(fix, now_s, repeat)

    def _estimate(self, fix: Fix | None, now_s: float, repeat: int) -> dict[str, Any] | None:
        tel = self.link.telemetry
        week, ms = gps_week_ms(tel.autopilot_time(now_s))
        base = {"time_usec": max(0, round(tel.autopilot_time(now_s) * 1e6)), "time_week_ms": ms, "time_week": week}
        age = None if fix is None else now_s - fix.capture_s
        if fix is None or age is None or age > self.config.max_coast_s:
            if self.no_fix == "silent":
                return None
            return {**base, "ignore_flags": IGNORE_ALL, "fix_type": FIX_NONE, "lat": 0, "lon": 0, "alt": 0.0,
                    "hdop": 0.0, "vdop": 0.0, "vn": 0.0, "ve": 0.0, "vd": 0.0, "speed_accuracy": 0.0,
                    "horiz_accuracy": 0.0, "vert_accuracy": 0.0, "satellites_visible": 0, "yaw": 0}  # fmt: skip
        age = max(age, 0.0)
        flags = IGNORE_VDOP | IGNORE_VEL_VERT | IGNORE_VERT_ACCURACY
        src = self.config.velocity
        moved: tuple[float, float] | None = (0.0, 0.0)
        vel: tuple[float, float] | None = None
        if fix.vn is not None and fix.ve is not None and self.config.send_velocity:
            vel = (fix.vn, fix.ve)
        if src == "autopilot":
            moved = tel.displacement(fix.capture_s, now_s)
        elif src == "track" and fix.vn is not None and fix.ve is not None:
            moved = (fix.vn * age, fix.ve * age)
        if moved is None:  # no velocity to propagate with: hold the fix, and say how little it is worth
            moved, sigma_v = (0.0, 0.0), VELOCITY_SIGMA_MPS["none"]
        else:
            sigma_v = self.config.sigma_v
        lat, lon = fix.latitude, fix.longitude
        dist = math.hypot(*moved)
        if dist > 1e-3:
            lon, lat, _ = GEOD.fwd(lon, lat, math.degrees(math.atan2(moved[1], moved[0])), dist)
        if vel is None:
            flags |= IGNORE_VEL_HORIZ | IGNORE_SPEED_ACCURACY
            vel = (0.0, 0.0)
        k = max(1, repeat) if self.config.repeat_inflation else 1
        acc = math.sqrt(k * (fix.sigma_m**2 + self.config.min_accuracy_m**2) + (sigma_v * age) ** 2)
        alt = tel.at("alt_msl", now_s)
        if alt is None:
            flags |= IGNORE_ALT
        return {**base, "ignore_flags": flags, "fix_type": FIX_3D, "lat": degE7(lat), "lon": degE7(lon),
                "alt": float(alt[0]) if alt else 0.0, "hdop": max(acc / HDOP_UERE_M, 0.01), "vdop": 0.0,
                "vn": float(vel[0]), "ve": float(vel[1]), "vd": 0.0, "speed_accuracy": float(sigma_v),
                "horiz_accuracy": float(acc), "vert_accuracy": 0.0, "satellites_visible": SATELLITES_VISIBLE,
                "yaw": yaw_cdeg(fix.heading_deg)}  # fmt: skip

    def _run(self) -> None:
        period = 1.0 / self.config.rate_hz
        next_t = time.monotonic()
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            next_t += period
            if next_t < time.monotonic():  # fell behind (a stalled machine): no burst to catch up
                next_t = time.monotonic() + period
            with self._lock:
                fix, repeat = self.fix, self.repeats + 1
            fields = self._estimate(fix, time.time() - self.config.lag_s, repeat)
            if fields is None:
                continue
            self.link.send_gps_input(fields)
            with self._lock:
                if fields["fix_type"] != FIX_NONE and self.fix is fix:  # (a newer fix starts again at 1)
                    self.repeats = repeat
            self.sent += 1
            self.sent_no_fix += fields["fix_type"] == FIX_NONE
