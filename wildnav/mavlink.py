"""MAVLink link to an autopilot (pymavlink): fixes out as ``GPS_INPUT``, telemetry in, HEARTBEAT at 1 Hz.

Out
---
* ``HEARTBEAT`` as ``MAV_TYPE_ONBOARD_CONTROLLER`` / ``MAV_AUTOPILOT_INVALID`` every second (sender thread).
* One ``GPS_INPUT`` per localized photo (:func:`gps_input_fields`): the fix's lat/lon (degE7, rounded), the
  photo's capture time as GPS week / ms of week (:func:`gps_week_ms`), ``fix_type`` 3 (3D),
  ``horiz_accuracy`` = the fix's ``sigma_m``, ``hdop`` = ``sigma_m / HDOP_UERE_M``, ``satellites_visible`` =
  :data:`SATELLITES_VISIBLE`, the track's velocity (north/east; vertical ignored) when tracking, else velocity
  ignored, ``yaw`` = the fix's heading in cdeg (36000 for north; 0 = unknown), ``alt`` = the autopilot's own
  MSL altitude at the photo's time when known, else ignored. A ``no_fix`` sends, by policy
  (:data:`NO_FIX_POLICIES`), an explicit ``fix_type`` 1 (NO_FIX) with every field flagged ignored
  (``report``, the default) or nothing (``silent``); docs/mavlink.md explains the choice for ArduPilot and PX4.
* Or, with ``message="global_position_sensor"``, one ``GLOBAL_POSITION_SENSOR`` (source VISION) per fix for
  PX4's auxiliary global position fusion.
* ``MAV_CMD_SET_MESSAGE_INTERVAL`` for ATTITUDE, GLOBAL_POSITION_INT, DISTANCE_SENSOR and ALTITUDE each time
  an autopilot's HEARTBEAT is seen after the link was down (so a serial port with no streams set up works).

In
--
``ATTITUDE``, ``GLOBAL_POSITION_INT``, ``DISTANCE_SENSOR`` and ``ALTITUDE`` from the autopilot go into a
:class:`wildnav.telemetry.Telemetry`.

Link loss
---------
Nothing here waits for the autopilot: a fix is written at once from the caller's thread (a non-blocking
socket, or a serial port without flow control: a write never waits for the peer; a failed write drops the
message), heartbeats and stream requests go through a bounded queue to a sender thread (the oldest is dropped
when it is full), a receiver thread reads. When nothing has arrived for :data:`LINK_TIMEOUT_S`, a TCP or
serial connection is closed and reopened (with back-off); UDP needs nothing (pymavlink replies to the address
it last heard from). Localization never waits for the link.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wildnav.errors import InvalidInputError, WildnavError
from wildnav.telemetry import Telemetry

log = logging.getLogger(__name__)

SATELLITES_VISIBLE = 10  # >= 6, the least ArduPilot's EKF3 and PX4's EKF2 accept for a GPS; see docs/mavlink.md
HDOP_UERE_M = 3.0  # hdop = horizontal 1-sigma / this (a consumer receiver's range error scale)
LINK_TIMEOUT_S = 3.0  # no message for this long: the link is down
HEARTBEAT_PERIOD_S = 1.0
GPS_EPOCH_UNIX_S = 315964800  # 1980-01-06T00:00:00Z
GPS_LEAP_S = 18  # GPS - UTC since 2017-01-01
WEEK_MS = 604_800_000
NO_FIX_POLICIES = ("report", "silent")
MESSAGES = ("gps_input", "global_position_sensor")
STREAM_RATES_HZ = {"ATTITUDE": 20.0, "GLOBAL_POSITION_INT": 10.0, "DISTANCE_SENSOR": 10.0, "ALTITUDE": 10.0,
                   "SYSTEM_TIME": 1.0}
URL_PREFIXES = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcp:", "tcpin:")

# GPS_INPUT_IGNORE_FLAGS
IGNORE_ALT, IGNORE_HDOP, IGNORE_VDOP, IGNORE_VEL_HORIZ, IGNORE_VEL_VERT = 1, 2, 4, 8, 16
IGNORE_SPEED_ACCURACY, IGNORE_HORIZ_ACCURACY, IGNORE_VERT_ACCURACY = 32, 64, 128
IGNORE_ALL = 255
FIX_NONE, FIX_3D = 1, 3


class LinkError(WildnavError, OSError):
    """The MAVLink connection could not be opened."""


def _peer_closed() -> None:
    raise ConnectionResetError("the TCP peer closed the connection")


def import_mavutil() -> Any:
    """pymavlink's ``mavutil`` with MAVLink 2 (GPS_INPUT's ``yaw`` is an extension field); a clear error if absent."""
    os.environ.setdefault("MAVLINK20", "1")
    try:
        from pymavlink import mavutil
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise InvalidInputError("--mavlink needs pymavlink: pip install 'wildnav[mavlink]'") from exc
    return mavutil


def gps_week_ms(unix_s: float) -> tuple[int, int]:
    """GPS week number and milliseconds of the week of a POSIX (UTC) time."""
    total_ms = round((unix_s - GPS_EPOCH_UNIX_S + GPS_LEAP_S) * 1000.0)
    week, ms = divmod(total_ms, WEEK_MS)
    return int(week), int(ms)


def yaw_cdeg(heading_deg: float | None) -> int:
    """MAVLink yaw in centidegrees: 1..36000 (36000 = north), 0 = unknown."""
    if heading_deg is None or not math.isfinite(heading_deg):
        return 0
    c = round(heading_deg * 100.0) % 36000
    return 36000 if c == 0 else int(c)


def degE7(value: float) -> int:  # noqa: N802 (MAVLink's unit name)
    return round(value * 1e7)


def gps_input_fields(
    result: Any, capture_unix_s: float, *, gps_id: int = 0, alt_msl_m: float | None = None
) -> dict[str, Any]:
    """The ``GPS_INPUT`` fields for a localization result (a fix, or an explicit NO_FIX for anything else)."""
    week, ms = gps_week_ms(capture_unix_s)
    base = {"time_usec": max(0, round(capture_unix_s * 1e6)), "gps_id": gps_id, "time_week_ms": ms, "time_week": week}
    if not result.is_fix or result.latitude is None or result.longitude is None:
        return {**base, "ignore_flags": IGNORE_ALL, "fix_type": FIX_NONE, "lat": 0, "lon": 0, "alt": 0.0,
                "hdop": 0.0, "vdop": 0.0, "vn": 0.0, "ve": 0.0, "vd": 0.0, "speed_accuracy": 0.0,
                "horiz_accuracy": 0.0, "vert_accuracy": 0.0, "satellites_visible": 0, "yaw": 0}  # fmt: skip
    flags = IGNORE_VDOP | IGNORE_VEL_VERT | IGNORE_SPEED_ACCURACY | IGNORE_VERT_ACCURACY
    sigma = result.extra.get("sigma_m")
    if sigma is None or not math.isfinite(sigma) or sigma <= 0:
        flags |= IGNORE_HDOP | IGNORE_HORIZ_ACCURACY
        sigma = 0.0
    if alt_msl_m is None:
        flags |= IGNORE_ALT
    speed, course = result.extra.get("speed_mps"), result.extra.get("course_deg")
    vn = ve = 0.0
    if speed is not None and course is not None:
        vn, ve = speed * math.cos(math.radians(course)), speed * math.sin(math.radians(course))
    else:
        flags |= IGNORE_VEL_HORIZ
    return {**base, "ignore_flags": flags, "fix_type": FIX_3D, "lat": degE7(result.latitude),
            "lon": degE7(result.longitude), "alt": float(alt_msl_m or 0.0),
            "hdop": max(sigma / HDOP_UERE_M, 0.01) if sigma else 0.0, "vdop": 0.0, "vn": vn, "ve": ve, "vd": 0.0,
            "speed_accuracy": 0.0, "horiz_accuracy": float(sigma), "vert_accuracy": 0.0,
            "satellites_visible": SATELLITES_VISIBLE, "yaw": yaw_cdeg(result.heading_deg)}  # fmt: skip


def parse_url(url: str) -> tuple[str, int | None]:
    """``(device, baud)``: a pymavlink connection string, or a serial device with an optional ``,BAUD``."""
    url = url.strip()
    if not url:
        raise InvalidInputError("--mavlink needs a connection string, e.g. udpout:127.0.0.1:14550")
    if url.startswith(URL_PREFIXES):
        host = url.split(":", 1)[1]
        if ":" not in host or not host.rsplit(":", 1)[1].isdigit():
            raise InvalidInputError(f"--mavlink {url}: expected {url.split(':', 1)[0]}:HOST:PORT")
        return url, None
    device, _, baud = url.partition(",")
    if not (device.startswith("/") or device.upper().startswith("COM")):
        raise InvalidInputError(
            f"--mavlink {url}: not a connection string (udpin:, udpout:, tcp:, tcpin: HOST:PORT, or a serial "
            "device such as /dev/ttyAMA0,921600)"
        )
    if baud and not baud.isdigit():
        raise InvalidInputError(f"--mavlink {url}: the baud rate must be a number, got {baud!r}")
    return device, int(baud) if baud else 57600


@dataclass
class LinkStats:
    """What went over the link (for ``mavlink-check``, tests and the run summary)."""

    received: Counter[str] = field(default_factory=Counter)
    sent: Counter[str] = field(default_factory=Counter)
    dropped: int = 0
    reconnects: int = 0
    last_heartbeat: dict[str, Any] | None = None
    last_rx_s: float | None = None  # monotonic
    last_send_s: float | None = None  # monotonic


class MavlinkLink:
    """A MAVLink connection with its sender and receiver threads; use as a context manager."""

    def __init__(
        self,
        url: str,
        *,
        telemetry: Telemetry | None = None,
        source_system: int = 1,
        source_component: int = 191,  # MAV_COMP_ID_ONBOARD_COMPUTER
        gps_id: int = 0,
        no_fix: str = "report",
        message: str = "gps_input",
        request_streams: bool = True,
        heartbeat_period_s: float = HEARTBEAT_PERIOD_S,
        on_message: Callable[[Any], None] | None = None,
        extra_streams: dict[str, float] | None = None,
    ) -> None:
        if no_fix not in NO_FIX_POLICIES:
            raise InvalidInputError(f"no-fix policy must be one of {', '.join(NO_FIX_POLICIES)}, got {no_fix!r}")
        if message not in MESSAGES:
            raise InvalidInputError(f"MAVLink message must be one of {', '.join(MESSAGES)}, got {message!r}")
        self.url = url
        self.device, self.baud = parse_url(url)
        self.telemetry = telemetry if telemetry is not None else Telemetry()
        self.source_system, self.source_component = source_system, source_component
        self.gps_id, self.no_fix, self.message = gps_id, no_fix, message
        self.request_streams = request_streams
        self.heartbeat_period_s = heartbeat_period_s
        self.on_message = on_message
        self.listeners: list[Callable[[Any], None]] = []  # more message hooks (e.g. wildnav.simcamera)
        self.stream_rates_hz = {**STREAM_RATES_HZ, **(extra_streams or {})}
        self.stats = LinkStats()
        self.autopilot: tuple[int, int] | None = None  # (sysid, compid) of the autopilot heard
        self._mavutil = import_mavutil()
        self._conn: Any = None
        self._queue: queue.Queue[tuple[str, dict[str, Any]]] = queue.Queue(maxsize=64)
        self._stop = threading.Event()
        self._send_lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._streams_requested = False
        self._opened_s = 0.0
        self._backoff_s = 0.5

    # -- life cycle --------------------------------------------------------------------------------------------
    def start(self) -> MavlinkLink:
        """Open the connection (UDP/serial errors raise :class:`LinkError`; TCP retries in the background)."""
        try:
            self._open()
        except LinkError:
            if not self.device.startswith("tcp:"):
                raise
            log.warning("MAVLink %s: not connected yet; retrying in the background", self.url)
        for target, name in ((self._receive_loop, "mavlink-rx"), (self._send_loop, "mavlink-tx")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        """Stop the threads (after sending what is queued, for at most 1 s) and close the connection."""
        deadline = time.monotonic() + 1.0
        while not self._queue.empty() and time.monotonic() < deadline and self._conn is not None:
            time.sleep(0.01)
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        self._close_conn()

    def __enter__(self) -> MavlinkLink:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_for_autopilot(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the autopilot's first ATTITUDE (or any message); True when heard."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.stats.received["ATTITUDE"] or (self.connected and time.monotonic() > end - timeout_s / 2):
                return True
            time.sleep(0.02)
        return self.connected

    @property
    def connected(self) -> bool:
        """Whether the autopilot was heard within :data:`LINK_TIMEOUT_S`."""
        rx = self.stats.last_rx_s
        return rx is not None and time.monotonic() - rx <= LINK_TIMEOUT_S

    # -- sending -----------------------------------------------------------------------------------------------
    def publish(self, result: Any, capture_unix_s: float) -> bool:
        """Send the message for one localization result now; False when the policy sends nothing."""
        if not result.is_fix and self.no_fix == "silent":
            return False
        alt = self.telemetry.at("alt_msl", capture_unix_s)
        if self.message == "gps_input":
            fields = gps_input_fields(result, self.telemetry.autopilot_time(capture_unix_s), gps_id=self.gps_id,
                                      alt_msl_m=alt[0] if alt else None)  # fmt: skip
            self._send("gps_input", fields)
            return True
        now = time.time()
        fix = result.is_fix and result.latitude is not None and result.longitude is not None
        sigma = result.extra.get("sigma_m") if fix else None
        target = self.autopilot[0] if self.autopilot else 0
        fields = {
            "target_system": target, "target_component": 0, "id": self.gps_id, "time_usec": round(now * 1e6),
            "processing_time": max(0, min(round((now - capture_unix_s) * 1e6), 2**32 - 1)),
            "source": 2, "flags": 0 if fix else 1,  # GLOBAL_POSITION_SRC_VISION; GLOBAL_POSITION_UNHEALTHY
            "lat": degE7(result.latitude) if fix else 0, "lon": degE7(result.longitude) if fix else 0,
            "alt_ellipsoid": float("nan"), "alt": alt[0] if alt and fix else float("nan"),
            "eph": float(sigma) if sigma else float("nan"), "epv": float("nan"),
        }  # fmt: skip
        self._send("global_position_sensor", fields)
        return True

    def send_gps_input(self, fields: dict[str, Any]) -> None:
        """Send ready-made ``GPS_INPUT`` fields now (:mod:`wildnav.gpsbridge` between fixes)."""
        self._send("gps_input", {**fields, "gps_id": self.gps_id})

    def send_vision_speed(self, t_unix_s: float, vn: float, ve: float, vd: float, sigma_mps: float) -> None:
        """Send ``VISION_SPEED_ESTIMATE`` now: a velocity (m/s, north-east-down) measured at wall time ``t_unix_s``
        (:mod:`wildnav.odometry`), with ``sigma_mps`` on the diagonal of its covariance."""
        var = float(sigma_mps) ** 2
        self._send("vision_speed_estimate", {
            "usec": max(0, round(t_unix_s * 1e6)), "x": float(vn), "y": float(ve), "z": float(vd),
            "covariance": [var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var], "reset_counter": 0,
        })  # fmt: skip

    def _enqueue(self, kind: str, fields: dict[str, Any]) -> None:
        while True:
            try:
                self._queue.put_nowait((kind, fields))
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.stats.dropped += 1
                except queue.Empty:
                    pass

    def _send(self, kind: str, fields: dict[str, Any]) -> None:
        conn = self._conn
        if conn is None:
            self.stats.dropped += 1
            return
        try:
            with self._send_lock:  # the caller's fixes and the sender thread's heartbeats share the sequence
                getattr(conn.mav, f"{kind}_send")(**fields)
        except (OSError, ValueError) as exc:  # a dead serial port / TCP peer: the receiver reopens it
            log.debug("MAVLink send %s failed: %s", kind, exc)
            self.stats.dropped += 1
            return
        self.stats.sent[kind] += 1
        self.stats.last_send_s = time.monotonic()

    def _heartbeat_fields(self) -> dict[str, Any]:
        m = self._mavutil.mavlink
        return {"type": m.MAV_TYPE_ONBOARD_CONTROLLER, "autopilot": m.MAV_AUTOPILOT_INVALID, "base_mode": 0,
                "custom_mode": 0, "system_status": m.MAV_STATE_ACTIVE}  # fmt: skip

    def _send_loop(self) -> None:
        next_beat = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_beat:
                self._send("heartbeat", self._heartbeat_fields())
                next_beat = now + self.heartbeat_period_s
            try:
                kind, fields = self._queue.get(timeout=max(0.0, min(next_beat - time.monotonic(), 0.2)))
            except queue.Empty:
                continue
            self._send(kind, fields)

    def _request_streams(self, sysid: int, compid: int) -> None:
        m = self._mavutil.mavlink
        for name, hz in self.stream_rates_hz.items():
            msg_id = getattr(m, f"MAVLINK_MSG_ID_{name}")
            self._enqueue("command_long", {
                "target_system": sysid, "target_component": compid, "command": m.MAV_CMD_SET_MESSAGE_INTERVAL,
                "confirmation": 0, "param1": float(msg_id), "param2": 1e6 / hz, "param3": 0.0, "param4": 0.0,
                "param5": 0.0, "param6": 0.0, "param7": 0.0,
            })  # fmt: skip

    # -- receiving ---------------------------------------------------------------------------------------------
    def _open(self) -> None:
        kwargs: dict[str, Any] = {"source_system": self.source_system, "source_component": self.source_component}
        if self.baud is not None:
            if not Path(self.device).exists():
                raise LinkError(f"--mavlink {self.url}: serial device {self.device} does not exist")
            kwargs["baud"] = self.baud
        if self.device.startswith("tcp:"):
            kwargs.update(autoreconnect=False, retries=0)
        try:
            conn = self._mavutil.mavlink_connection(self.device, **kwargs)
        except Exception as exc:  # pymavlink raises OSError, serial.SerialException or bare Exception
            raise LinkError(f"--mavlink {self.url}: cannot open: {exc}") from exc
        if self.device.startswith("tcp:"):  # pymavlink would print and spin on EOF: raise, and let us reopen
            conn.handle_eof = conn.handle_disconnect = _peer_closed
        self._conn = conn
        self._opened_s = time.monotonic()
        self._backoff_s = 0.5

    def _close_conn(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception as exc:  # closing a broken port may fail; it is dropped either way
                log.debug("MAVLink close: %s", exc)

    def _stream_link(self) -> bool:
        return not self.device.startswith("udp")

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            if self._conn is None:
                if self._stop.wait(self._backoff_s):
                    return
                try:
                    self._open()
                    self.stats.reconnects += 1
                    log.info("MAVLink %s: reopened", self.url)
                except LinkError as exc:
                    log.debug("%s", exc)
                    self._backoff_s = min(self._backoff_s * 2.0, 5.0)
                continue
            try:
                msg = self._conn.recv_match(blocking=True, timeout=0.1)
            except Exception as exc:  # a serial port unplugged, a TCP reset, a closed socket
                log.warning("MAVLink %s: link error (%s); reopening", self.url, exc)
                self._close_conn()
                self._streams_requested = False
                continue
            now = time.monotonic()
            if msg is None:
                quiet_since = self.stats.last_rx_s if self.stats.last_rx_s is not None else self._opened_s
                if now - quiet_since > LINK_TIMEOUT_S:
                    self._streams_requested = False  # ask again when the autopilot comes back
                    if self._stream_link() and now - self._opened_s > LINK_TIMEOUT_S:
                        log.warning("MAVLink %s: nothing for %.0f s; reopening", self.url, LINK_TIMEOUT_S)
                        self._close_conn()
                continue
            self._handle(msg, now)

    def _handle(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.source_system, self.source_component):
            return  # our own message echoed back
        m = self._mavutil.mavlink
        if kind == "HEARTBEAT":
            if msg.autopilot == m.MAV_AUTOPILOT_INVALID or msg.type in (m.MAV_TYPE_GCS, m.MAV_TYPE_ONBOARD_CONTROLLER):
                return  # a ground station or another companion computer, not the autopilot
            self.autopilot = src
            self.stats.last_heartbeat = {"sysid": src[0], "compid": src[1], "type": msg.type,
                                         "autopilot": msg.autopilot, "system_status": msg.system_status}  # fmt: skip
            if self.request_streams and not self._streams_requested:
                self._request_streams(*src)
                self._streams_requested = True
        elif self.autopilot is not None and src != self.autopilot:
            return  # telemetry of another system or component
        self.stats.received[kind] += 1
        self.stats.last_rx_s = now
        self._telemetry(kind, msg)
        if self.on_message is not None:
            self.on_message(msg)
        for listener in self.listeners:
            listener(msg)

    def _telemetry(self, kind: str, msg: Any) -> None:
        tel = self.telemetry
        if kind == "ATTITUDE":
            t = tel.stamp(msg.time_boot_ms)
            tel.add("attitude", t, math.degrees(msg.roll), math.degrees(msg.pitch), math.degrees(msg.yaw) % 360.0)
        elif kind == "GLOBAL_POSITION_INT":
            t = tel.stamp(msg.time_boot_ms)
            tel.add("relative_alt", t, msg.relative_alt / 1000.0)
            tel.add("alt_msl", t, msg.alt / 1000.0)
            tel.add("velocity", t, msg.vx / 100.0, msg.vy / 100.0)
        elif kind == "SYSTEM_TIME":
            tel.set_autopilot_clock(msg.time_unix_usec / 1e6, tel.stamp(msg.time_boot_ms))
        elif kind == "DISTANCE_SENSOR":
            if msg.orientation == self._mavutil.mavlink.MAV_SENSOR_ROTATION_PITCH_270 and (
                msg.min_distance <= msg.current_distance <= msg.max_distance
            ):
                tel.add("range", tel.stamp(msg.time_boot_ms), msg.current_distance / 100.0)
        elif kind == "ALTITUDE" and math.isfinite(msg.altitude_terrain) and msg.altitude_terrain > -1000.0:
            tel.add("terrain", tel.stamp(None), msg.altitude_terrain)  # its time_usec may be boot or epoch: arrival
