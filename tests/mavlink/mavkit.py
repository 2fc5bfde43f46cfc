"""A real MAVLink peer on loopback UDP, driven by pymavlink, playing the autopilot for the tests and the bench.

It listens (``udpin``) on a free port, streams HEARTBEAT (quadrotor, ArduPilot) at 2 Hz, ATTITUDE at 20 Hz and
GLOBAL_POSITION_INT at 10 Hz (optionally DISTANCE_SENSOR) to whoever last talked to it, and records every
GPS_INPUT, GLOBAL_POSITION_SENSOR, HEARTBEAT and COMMAND_LONG it receives with the wall time of arrival.
``stop()`` closes its socket (the link is lost); ``start()`` opens it again on the same port.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

VIDEO_FPS = 8.0  # the tests' hover video (conftest.hover_video)
VIDEO_S = 5.0


def free_udp_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Received:
    t: float  # wall clock at arrival
    msg: Any


@dataclass
class AutopilotPeer:
    port: int = field(default_factory=free_udp_port)
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0
    relative_alt_m: float = 80.0
    alt_msl_m: float = 180.0
    range_m: float | None = None
    sysid: int = 1
    compid: int = 1
    tcp: bool = False  # listen on TCP (tcpin) instead of UDP
    received: list[Received] = field(default_factory=list)
    _conn: Any = None
    _thread: threading.Thread | None = None
    _stop: threading.Event = field(default_factory=threading.Event)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _t0: float = field(default_factory=time.monotonic)

    def __post_init__(self) -> None:
        if self.tcp:
            self.port = free_udp_port(socket.SOCK_STREAM)

    @property
    def url(self) -> str:
        """What wildnav connects to."""
        return f"tcp:127.0.0.1:{self.port}" if self.tcp else f"udpout:127.0.0.1:{self.port}"

    def start(self) -> AutopilotPeer:
        listen = f"tcpin:127.0.0.1:{self.port}" if self.tcp else f"udpin:127.0.0.1:{self.port}"
        self._conn = mavutil.mavlink_connection(listen, source_system=self.sysid, source_component=self.compid)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> AutopilotPeer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def messages(self, kind: str) -> list[Received]:
        with self._lock:
            return [r for r in self.received if r.msg.get_type() == kind]

    def _run(self) -> None:
        conn = self._conn
        due = {"HEARTBEAT": 0.0, "ATTITUDE": 0.0, "GLOBAL_POSITION_INT": 0.0, "DISTANCE_SENSOR": 0.0}
        period = {"HEARTBEAT": 0.5, "ATTITUDE": 0.05, "GLOBAL_POSITION_INT": 0.1, "DISTANCE_SENSOR": 0.1}
        while not self._stop.is_set():
            while True:
                msg = conn.recv_match(blocking=False)
                if msg is None:
                    break
                if msg.get_type() in ("GPS_INPUT", "GLOBAL_POSITION_SENSOR", "HEARTBEAT", "COMMAND_LONG",
                                      "VISION_SPEED_ESTIMATE"):
                    with self._lock:
                        self.received.append(Received(time.time(), msg))
            now = time.monotonic()
            boot_ms = int((now - self._t0) * 1000)
            if (conn.port is not None) if self.tcp else conn.clients:  # someone is connected: stream to them
                for kind, t in due.items():
                    if now < t:
                        continue
                    due[kind] = now + period[kind]
                    self._send(conn, kind, boot_ms)
            self._stop.wait(0.005)

    def _send(self, conn: Any, kind: str, boot_ms: int) -> None:
        m = mavutil.mavlink
        if kind == "HEARTBEAT":
            conn.mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, m.MAV_STATE_ACTIVE)
        elif kind == "ATTITUDE":
            yaw = math.radians((self.yaw_deg + 180.0) % 360.0 - 180.0)
            conn.mav.attitude_send(boot_ms, math.radians(self.roll_deg), math.radians(self.pitch_deg), yaw, 0, 0, 0)
        elif kind == "GLOBAL_POSITION_INT":
            conn.mav.global_position_int_send(boot_ms, 0, 0, round(self.alt_msl_m * 1000),
                                              round(self.relative_alt_m * 1000), 0, 0, 0, 65535)
        elif kind == "DISTANCE_SENSOR" and self.range_m is not None:
            conn.mav.distance_sensor_send(boot_ms, 10, 20000, round(self.range_m * 100), 0, 0,
                                          m.MAV_SENSOR_ROTATION_PITCH_270, 0)


class PtyAutopilot:
    """The autopilot on the master side of a pseudo-terminal: wildnav opens ``device`` like a serial port."""

    def __init__(self) -> None:
        import tty

        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.device = os.ttyname(self.slave)
        self.mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.received: list[Any] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> PtyAutopilot:
        os.set_blocking(self.master, False)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        os.close(self.master)
        os.close(self.slave)

    def _run(self) -> None:
        m = mavutil.mavlink
        t0, next_send = time.monotonic(), 0.0
        while not self._stop.is_set():
            try:
                data = os.read(self.master, 4096)
            except BlockingIOError:
                data = b""
            except OSError:
                return
            for msg in self.mav.parse_buffer(data) or []:
                self.received.append(msg)
            now = time.monotonic()
            if now >= next_send:
                next_send = now + 0.1
                boot = int((now - t0) * 1000)
                for msg in (self.mav.heartbeat_encode(m.MAV_TYPE_FIXED_WING, m.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4),
                            self.mav.attitude_encode(boot, 0.0, 0.0, math.radians(45.0), 0, 0, 0),
                            self.mav.global_position_int_encode(boot, 0, 0, 150000, 60000, 0, 0, 0, 65535)):
                    with contextlib.suppress(OSError):  # the tty buffer is full while nobody reads
                        os.write(self.master, msg.pack(self.mav))
            self._stop.wait(0.01)
