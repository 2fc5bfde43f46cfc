"""ArduPilot SITL in the loop: start ArduCopter, fly it from a ground-station link, record truth and estimate.

Used by ``bench/bench_sitl.py`` and the SITL tests; usable for your own loops::

    with Sitl(find_sitl(), home=(lat, lon, 0.0), workdir=tmp, params=GNSS_LOSS_PARAMS) as sitl:
        with Vehicle(sitl.url(0)) as gcs:          # SERIAL0: the bench's ground station
            ...                                    # wildnav run --mavlink sitl.url(1) --mavlink-gps-id 1
            gcs.set_mode("GUIDED"); gcs.arm(); gcs.takeoff(120.0)

* :func:`find_sitl`: ``$WILDNAV_SITL``, else ``../shared/tools/ardupilot-sitl/arducopter`` beside the
  project's checkout, else ``arducopter`` on PATH.
* :class:`Sitl`: SITL instance ``N`` (``-I N``: every TCP port moves by 10·N) in a working folder, with
  ArduPilot's default copter parameters (``copter.parm`` beside the binary, when there) plus ours. It dies
  with its parent (``PR_SET_PDEATHSIG``). Ports: SERIAL0 ``5760+10N`` (SITL waits for it), SERIAL1 ``5762``,
  SERIAL2 ``5763`` (left free for an outside observer).
* :class:`Vehicle`: a ground-station connection whose receiver thread keeps the truth (``SIMSTATE``), the
  EKF's estimate (``GLOBAL_POSITION_INT``, ``EKF_STATUS_REPORT``), both GPS (``GPS_RAW_INT``, ``GPS2_RAW``),
  the mode and the status texts, each stamped on the wall clock; and commands: parameters, modes, arming,
  take-off, an AUTO mission.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wildnav.errors import WildnavError
from wildnav.geo import distance_m
from wildnav.mavlink import import_mavutil

log = logging.getLogger(__name__)
SITL_ENV = "WILDNAV_SITL"
SHARED_SITL = Path("shared/tools/ardupilot-sitl/arducopter")  # beside the project's checkout
BASE_PORT = 5760
# GNSS lost at altitude: SITL's simulated GPS is GPS1; wildnav's GPS_INPUT (gps_id 1) is GPS2; the EKF takes
# its horizontal position from the GPS that AP_GPS selects (GPS_AUTO_SWITCH 1: the best), its height from the
# barometer, and NO velocity from the GPS (EK3_SRC1_VELXY 0): wildnav measures no velocity, and ArduPilot's MAV
# driver keeps the last velocity it was given when GPS_INPUT flags it ignored (AP_GPS_MAV.cpp), which EKF3
# then fuses as a measurement: measured, the EKF fell behind an accelerating vehicle and its failsafe landed
# it within 5 s of the mission's start (docs/mavlink.md). Then SIM_GPS1_ENABLE 0 switches GPS1 off.
GNSS_LOSS_PARAMS: dict[str, float] = {
    "GPS1_TYPE": 1, "GPS2_TYPE": 14, "GPS_AUTO_SWITCH": 1, "GPS_PRIMARY": 0,
    "EK3_SRC1_POSXY": 3, "EK3_SRC1_VELXY": 0, "EK3_SRC1_POSZ": 1, "EK3_SRC1_VELZ": 0, "EK3_SRC1_YAW": 1,
    "SERIAL1_PROTOCOL": 2, "SERIAL2_PROTOCOL": 2,
    "WPNAV_SPEED": 800, "WPNAV_SPEED_UP": 500, "WPNAV_SPEED_DN": 300, "WPNAV_ACCEL": 200,
    "RTL_ALT": 12000, "LAND_SPEED_HIGH": 400, "FS_GCS_ENABLE": 0, "FS_THR_ENABLE": 0,
    # every pre-arm check but "GPS lock" (8): a camera cannot fix on the ground, so GPS2 has no fix at arming
    # ("GPS 2: Bad fix"); the loop checks GPS1's fix and the EKF itself before it arms
    "ARMING_CHECK": 2 + 4 + 16 + 32 + 64 + 128 + 256 + 1024 + 4096 + 8192,
}  # fmt: skip

#: ``bench_sitl --landing flow``: SITL's optical-flow sensor and rangefinder, and EKF3 source set 2 = position
#: from the GPS (wildnav), velocity from the optical flow, height from the baro; the bench switches to it on the
#: way down (:meth:`Vehicle.set_ekf_source_set`), where the photos stop giving fixes.
FLOW_LANDING_PARAMS: dict[str, float] = {
    "SIM_FLOW_ENABLE": 1, "FLOW_TYPE": 10, "RNGFND1_TYPE": 100, "RNGFND1_MIN_CM": 10, "RNGFND1_MAX_CM": 5000,
    "RNGFND1_ORIENT": 25,
    "EK3_SRC2_POSXY": 3, "EK3_SRC2_VELXY": 5, "EK3_SRC2_POSZ": 1, "EK3_SRC2_VELZ": 0, "EK3_SRC2_YAW": 1,
    "EK3_SRC_OPTIONS": 0,  # the flow only in set 2 (bit 0, "fuse all velocities", would fuse it from set 1 too)
}  # fmt: skip
#: ``bench_sitl --landing vo``: wildnav's own visual odometry (``VISION_SPEED_ESTIMATE``, wildnav.odometry) as
#: EKF3's velocity in source set 2 (ExternalNav), position still from the GPS (wildnav's fixes, while they come),
#: height from the baro. ``VISO_VEL_M_NSE`` is the velocity noise EKF3 gives every message (ArduPilot reads no
#: covariance from it); ``VISO_DELAY_MS``: how much older than its arrival a velocity is (half a frame interval at
#: 5 Hz plus the rendering and tracking).
VO_LANDING_PARAMS: dict[str, float] = {
    "VISO_TYPE": 1, "VISO_VEL_M_NSE": 0.2, "VISO_DELAY_MS": 120,
    "EK3_SRC2_POSXY": 3, "EK3_SRC2_VELXY": 6, "EK3_SRC2_POSZ": 1, "EK3_SRC2_VELZ": 0, "EK3_SRC2_YAW": 1,
    "EK3_SRC_OPTIONS": 0,
}  # fmt: skip
COPTER_MODES = {"STABILIZE": 0, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9}
EKF_POS_HORIZ_ABS = 0x10  # EKF_STATUS_REPORT flag: the EKF has an absolute horizontal position


class SitlError(WildnavError, RuntimeError):
    """SITL did not start, or the vehicle did not do what it was told in time."""


def find_sitl() -> Path | None:
    """The ``arducopter`` SITL binary: ``$WILDNAV_SITL``, the shared tools beside the checkout, or PATH."""
    env = os.environ.get(SITL_ENV)
    if env:
        return Path(env) if Path(env).is_file() else None
    for up in Path(__file__).resolve().parents[1:4]:
        cand = up / SHARED_SITL
        if cand.is_file() and os.access(cand, os.X_OK):
            return cand
    found = shutil.which("arducopter")
    return Path(found) if found else None


def _die_with_parent() -> None:
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class Sitl:
    """An ArduCopter SITL process (see module docstring); a context manager."""

    def __init__(self, binary: str | Path, *, home: tuple[float, float, float], workdir: str | Path,
                 instance: int = 0, params: dict[str, float] | None = None, speedup: float = 1.0,
                 heading_deg: float = 0.0) -> None:  # fmt: skip
        self.binary, self.instance, self.speedup = Path(binary), instance, speedup
        self.home, self.heading_deg = home, heading_deg
        self.workdir = Path(workdir)
        self.params = dict(params or {})
        self.proc: subprocess.Popen[bytes] | None = None

    def port(self, serial: int) -> int:
        return BASE_PORT + 10 * self.instance + (0 if serial == 0 else serial + 1)

    def url(self, serial: int) -> str:
        return f"tcp:127.0.0.1:{self.port(serial)}"

    def start(self) -> Sitl:
        self.workdir.mkdir(parents=True, exist_ok=True)
        ours = self.workdir / "wildnav.parm"
        ours.write_text("".join(f"{k} {v:g}\n" for k, v in self.params.items()))
        defaults = [str(p) for p in (self.binary.parent / "copter.parm", ours) if p.is_file()]
        lat, lon, alt = self.home
        cmd = [str(self.binary), "--model", "quad", "--speedup", f"{self.speedup:g}", f"-I{self.instance}", "-w",
               "--home", f"{lat:.7f},{lon:.7f},{alt:.2f},{self.heading_deg:.0f}", "--defaults", ",".join(defaults)]
        log.info("SITL: %s", " ".join(cmd))
        self.proc = subprocess.Popen(cmd, cwd=self.workdir, stdout=(self.workdir / "sitl.log").open("wb"),
                                     stderr=subprocess.STDOUT, preexec_fn=_die_with_parent)  # fmt: skip
        return self

    def stop(self) -> None:
        if self.proc is None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.proc = None

    def __enter__(self) -> Sitl:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


@dataclass
class Record:
    """What the ground station heard, stamped on the wall clock (POSIX s)."""

    truth: list[tuple[float, float, float]] = field(default_factory=list)  # t, lat, lon (SIMSTATE)
    ekf: list[tuple[float, float, float, float]] = field(default_factory=list)  # t, lat, lon, rel alt m
    ekf_flags: list[tuple[float, int, float, float]] = field(default_factory=list)  # t, flags, pos_h var, vel var
    gps1: list[tuple[float, int, float, float]] = field(default_factory=list)  # t, fix, lat, lon
    gps2: list[tuple[float, int, float, float]] = field(default_factory=list)
    texts: list[tuple[float, str]] = field(default_factory=list)
    modes: list[tuple[float, int]] = field(default_factory=list)
    reached: list[tuple[float, int]] = field(default_factory=list)  # t, mission item seq


class Vehicle:
    """A ground-station connection to SITL (see module docstring); a context manager."""

    def __init__(self, url: str, *, sysid: int = 255, connect_timeout_s: float = 30.0) -> None:
        self.url, self.sysid, self.connect_timeout_s = url, sysid, connect_timeout_s
        self.mavutil = import_mavutil()
        self.record = Record()
        self.conn: Any = None
        self.armed = False
        self.mode: int | None = None
        self.relative_alt = 0.0
        self.params: dict[str, float] = {}
        self._mission: list[dict[str, Any]] = []
        self._mission_ack = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.alive: Any = lambda: True  # checked while waiting: raise to abort (e.g. a helper process died)

    # -- connection --------------------------------------------------------------------------------------------
    def start(self) -> Vehicle:
        end = time.monotonic() + self.connect_timeout_s
        while True:
            try:
                self.conn = self.mavutil.mavlink_connection(self.url, source_system=self.sysid, autoreconnect=True)
                break
            except OSError as exc:
                if time.monotonic() > end:
                    raise SitlError(f"SITL at {self.url}: cannot connect: {exc}") from exc
                time.sleep(0.3)
        if self.conn.wait_heartbeat(timeout=max(1.0, end - time.monotonic())) is None:
            raise SitlError(f"SITL at {self.url}: no heartbeat")
        self.conn.mav.request_data_stream_send(self.conn.target_system, self.conn.target_component,
                                               self.mavutil.mavlink.MAV_DATA_STREAM_ALL, 10, 1)  # fmt: skip
        self._thread = threading.Thread(target=self._run, name="sitl-gcs", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
        if self.conn is not None:
            with contextlib.suppress(OSError, AttributeError):  # a reconnecting TCP may hold no socket at the end
                self.conn.close()

    def __enter__(self) -> Vehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.2)
            except Exception as exc:  # a closed socket at the end
                log.debug("GCS receive: %s", exc)
                time.sleep(0.1)
                continue
            if msg is not None:
                self._handle(msg, time.time())

    def _handle(self, msg: Any, t: float) -> None:
        kind, r = msg.get_type(), self.record
        if kind == "SIMSTATE":
            r.truth.append((t, msg.lat / 1e7, msg.lng / 1e7))
        elif kind == "GLOBAL_POSITION_INT":
            self.relative_alt = msg.relative_alt / 1000.0
            r.ekf.append((t, msg.lat / 1e7, msg.lon / 1e7, self.relative_alt))
        elif kind == "EKF_STATUS_REPORT":
            r.ekf_flags.append((t, int(msg.flags), float(msg.pos_horiz_variance), float(msg.velocity_variance)))
        elif kind == "GPS_RAW_INT":
            r.gps1.append((t, int(msg.fix_type), msg.lat / 1e7, msg.lon / 1e7))
        elif kind == "GPS2_RAW":
            r.gps2.append((t, int(msg.fix_type), msg.lat / 1e7, msg.lon / 1e7))
        elif kind == "STATUSTEXT":
            r.texts.append((t, str(msg.text)))
            log.info("SITL: %s", msg.text)
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            self.armed = bool(msg.base_mode & self.mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if msg.custom_mode != self.mode:
                self.mode = int(msg.custom_mode)
                r.modes.append((t, self.mode))
        elif kind == "PARAM_VALUE":
            self.params[str(msg.param_id)] = float(msg.param_value)
        elif kind == "MISSION_ITEM_REACHED":
            r.reached.append((t, int(msg.seq)))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if 0 <= msg.seq < len(self._mission):
                self.conn.mav.mission_item_int_send(**self._mission[msg.seq])
        elif kind == "MISSION_ACK":
            self._mission_ack.set()

    # -- commands ----------------------------------------------------------------------------------------------
    def set_param(self, name: str, value: float, timeout_s: float = 5.0) -> None:
        """Set a parameter and wait until SITL echoes the new value."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.conn.mav.param_set_send(self.conn.target_system, self.conn.target_component, name.encode(),
                                         float(value), self.mavutil.mavlink.MAV_PARAM_TYPE_REAL32)  # fmt: skip
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.0:
                if name in self.params and abs(self.params[name] - value) < 1e-6:
                    return
                time.sleep(0.05)
        raise SitlError(f"SITL did not take {name} = {value:g}")

    def set_mode(self, name: str, timeout_s: float = 10.0) -> None:
        mode = COPTER_MODES[name]
        self.wait(lambda: self.mode == mode, timeout_s, f"mode {name}",
                  every=lambda: self.conn.set_mode(mode))  # fmt: skip

    def arm(self, timeout_s: float = 60.0) -> None:
        """Arm (retrying while the pre-arm checks fail)."""
        self.wait(lambda: self.armed, timeout_s, "arming", every=self.conn.arducopter_arm, every_s=2.0)

    def takeoff(self, alt_m: float, timeout_s: float = 120.0) -> None:
        """In GUIDED, armed: climb to ``alt_m`` above home and wait until within 2 m of it."""
        m = self.mavutil.mavlink
        self.conn.mav.command_long_send(self.conn.target_system, self.conn.target_component,
                                        m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, alt_m)  # fmt: skip
        self.wait(lambda: self.relative_alt >= alt_m - 2.0, timeout_s, f"take-off to {alt_m:g} m")

    def upload_mission(self, waypoints: Sequence[tuple[float, float, float]], *, land: bool = True,
                       timeout_s: float = 20.0) -> int:  # fmt: skip
        """Upload ``(lat, lon, rel alt)`` waypoints (then LAND at the last one); returns the last item's seq."""
        m = self.mavutil.mavlink
        items: list[dict[str, Any]] = []

        def item(cmd: int, lat: float, lon: float, alt: float) -> None:
            items.append({"target_system": self.conn.target_system, "target_component": self.conn.target_component,
                          "seq": len(items), "frame": m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, "command": cmd,
                          "current": 0, "autocontinue": 1, "param1": 0.0, "param2": 0.0, "param3": 0.0,
                          "param4": float("nan"), "x": round(lat * 1e7), "y": round(lon * 1e7), "z": float(alt),
                          "mission_type": 0})  # fmt: skip

        item(m.MAV_CMD_NAV_WAYPOINT, *waypoints[0])  # seq 0: home (ArduPilot overwrites it)
        for wp in waypoints:
            item(m.MAV_CMD_NAV_WAYPOINT, *wp)
        if land:
            item(m.MAV_CMD_NAV_LAND, waypoints[-1][0], waypoints[-1][1], 0.0)
        self._mission = items
        self._mission_ack.clear()
        self.conn.mav.mission_count_send(self.conn.target_system, self.conn.target_component, len(items), 0)
        if not self._mission_ack.wait(timeout_s):
            raise SitlError("SITL did not acknowledge the mission")
        return len(items) - 1

    def start_mission(self) -> None:
        self.set_mode("AUTO")
        m = self.mavutil.mavlink
        self.conn.mav.command_long_send(self.conn.target_system, self.conn.target_component,
                                        m.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)  # fmt: skip

    def set_ekf_source_set(self, source_set: int) -> None:
        """Switch EKF3 to its source set 1, 2 or 3 (``EK3_SRCn_*``): MAV_CMD_SET_EKF_SOURCE_SET."""
        self.conn.mav.command_long_send(self.conn.target_system, self.conn.target_component,
                                        self.mavutil.mavlink.MAV_CMD_SET_EKF_SOURCE_SET, 0,
                                        float(source_set), 0, 0, 0, 0, 0, 0)  # fmt: skip

    def wait(self, cond: Any, timeout_s: float, what: str, *, every: Any = None, every_s: float = 1.0) -> None:
        end = time.monotonic() + timeout_s
        last = 0.0
        while not cond():
            self.alive()
            now = time.monotonic()
            if now > end:
                raise SitlError(f"SITL: timed out after {timeout_s:g} s waiting for {what}")
            if every is not None and now - last >= every_s:
                every()
                last = now
            time.sleep(0.1)

    def ekf_uses_gps(self) -> bool:
        """Whether the newest EKF_STATUS_REPORT has an absolute horizontal position (flag 0x10)."""
        flags = self.record.ekf_flags
        return bool(flags) and bool(flags[-1][1] & EKF_POS_HORIZ_ABS)



# ---------------------------------------------------------------------------------------------------------
# The scenario: GNSS lost at altitude, a mission flown on wildnav's fixes alone
# ---------------------------------------------------------------------------------------------------------


@dataclass
class LoopTimes:
    """Wall-clock marks of a loop (POSIX s; None when not reached)."""

    start: float = 0.0
    airborne: float | None = None  # at the flight height
    gnss_off: float | None = None
    mission_start: float | None = None
    mission_end: float | None = None  # the last waypoint reached
    landed: float | None = None  # disarmed after the mission


def wildnav_command(map_dir: str | Path, raster: str | Path, url: str, out_csv: str | Path, *,
                    rate_hz: float = 1.0, extra: Sequence[str] = ()) -> list[str]:  # fmt: skip
    """``wildnav run`` as the loop starts it: frames rendered at SITL's pose, fixes out as GPS2 (gps_id 1). Ctrl-C
    (SIGINT, :func:`stop_process`) is restored in it: a bench started in the background (``&``, ``nohup``) has
    SIGINT ignored, and its children would inherit that."""
    import sys

    code = ("import signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from wildnav.cli import main; main()")
    return [sys.executable, "-c", code, "run", "--map", str(map_dir),
            "--camera", f"sim:{raster}", "--rate", f"{rate_hz:g}", "--mavlink", url, "--mavlink-gps-id", "1",
            "--out", str(out_csv), "--no-progress", *extra]  # fmt: skip


def start_wildnav(cmd: Sequence[str], log_path: str | Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Start ``wildnav run`` (it dies with its parent); its output goes to ``log_path``."""
    return subprocess.Popen(list(cmd), stdout=Path(log_path).open("ab"), stderr=subprocess.STDOUT,
                            preexec_fn=_die_with_parent, env=env)  # fmt: skip


def stop_process(proc: subprocess.Popen | None, timeout_s: float = 15.0) -> None:
    """SIGINT (wildnav writes its CSV and summary), then SIGKILL after ``timeout_s``."""
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def wait_gps_ready(gcs: Vehicle, timeout_s: float = 120.0) -> None:
    """SITL's GPS1 has a 3-D fix and the EKF uses it (EKF_STATUS_REPORT 0x10)."""
    gcs.wait(lambda: bool(gcs.record.gps1) and gcs.record.gps1[-1][1] >= 3 and gcs.ekf_uses_gps(), timeout_s,
             "GPS1 3-D fix and the EKF using it")  # fmt: skip


def wait_gps2_fix(gcs: Vehicle, seconds: float, timeout_s: float) -> None:
    """wildnav's GPS2 has shown a 3-D fix for ``seconds`` without a break."""
    since: list[float | None] = [None]

    def ok() -> bool:
        g = gcs.record.gps2
        if not g or g[-1][1] < 3:
            since[0] = None
            return False
        since[0] = since[0] or time.time()
        return time.time() - since[0] >= seconds

    gcs.wait(ok, timeout_s, f"{seconds:g} s of wildnav fixes on GPS2")


def gnss_off(gcs: Vehicle) -> None:
    """Switch SITL's simulated GPS off (``SIM_GPS1_ENABLE`` 0 in this build; ``SIM_GPS_DISABLE`` 1 in older ones)."""
    try:
        gcs.set_param("SIM_GPS1_ENABLE", 0)
    except SitlError:
        gcs.set_param("SIM_GPS_DISABLE", 1)


def interpolate(track: Sequence[tuple[float, float, float]], t: float) -> tuple[float, float] | None:
    """``(lat, lon)`` of a ``(t, lat, lon)`` track at ``t`` (None outside it, or across a gap over 1 s)."""
    import bisect

    ts = [p[0] for p in track]
    i = bisect.bisect_left(ts, t)
    if i == 0 or i == len(ts):
        return None
    (t0, a0, o0), (t1, a1, o1) = track[i - 1][:3], track[i][:3]
    if t1 - t0 > 1.0:
        return None
    w = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
    return a0 + w * (a1 - a0), o0 + w * (o1 - o0)


def ekf_errors(record: Record, t0: float, t1: float) -> list[tuple[float, float]]:
    """``(t, metres)`` of the EKF's horizontal position against SITL's truth, for EKF samples in ``[t0, t1]``."""
    out = []
    for t, lat, lon, _ in record.ekf:
        if t0 <= t <= t1 and lat != 0.0:
            truth = interpolate(record.truth, t)
            if truth is not None:
                out.append((t, distance_m(lon, lat, truth[1], truth[0])))
    return out
