"""Optional: ArduPilot SITL as the autopilot (skipped unless an ``arducopter`` SITL binary is available). Found by
:func:`wildnav.sitl.find_sitl`: ``$WILDNAV_SITL``, ``../shared/tools/ardupilot-sitl/arducopter`` beside the checkout,
or ``arducopter`` on PATH. Instance 2 (ports 5780...), clear of a SITL run at the default instance. SITL starts with
``GPS1_TYPE = 14`` (its simulated receiver off), so the GPS it reports (GPS_RAW_INT) is the one wildnav feeds over
MAVLink.
"""

from __future__ import annotations

import csv
import ctypes
import os
import signal
import subprocess
import time

import pytest
from typer.testing import CliRunner

from wildnav.cli import app as wildnav_app
from wildnav.sitl import find_sitl

SITL = find_sitl()
pytestmark = pytest.mark.skipif(not SITL, reason="ArduPilot SITL (arducopter) is not installed")


def _die_with_parent() -> None:  # the SITL process ends when the test process dies
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@pytest.fixture()
def sitl(tmp_path, mav_flight):
    _, truth = mav_flight
    first = next(iter(truth.values()))
    defaults = tmp_path / "wildnav.parm"
    defaults.write_text("GPS1_TYPE 14\nGPS_TYPE 14\nSIM_GPS1_ENABLE 0\nSIM_GPS_DISABLE 1\nSERIAL0_PROTOCOL 2\n")
    home = f"{float(first['latitude']):.7f},{float(first['longitude']):.7f},100,0"
    proc = subprocess.Popen([str(SITL), "--model", "+", "--speedup", "1", "--home", home, "-I2", "--defaults",
                             str(defaults)], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            preexec_fn=_die_with_parent)  # fmt: skip
    try:
        time.sleep(3.0)
        yield "tcp:127.0.0.1:5780"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_sitl_heartbeat_and_gps_input_round_trip(sitl, small_world_map, mav_flight, tmp_path):
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    photos, _ = mav_flight
    res = CliRunner().invoke(wildnav_app, ["mavlink-check", sitl, "--timeout", "10"])
    assert res.exit_code == 0, res.output
    assert "MAV_AUTOPILOT_ARDUPILOTMEGA" in res.stdout and "attitude: roll" in res.stdout
    out = tmp_path / "r.csv"
    res = CliRunner().invoke(wildnav_app, ["run", "--map", str(small_world_map), "--extractor", "sift", "--out",
                                           str(out), "--no-progress", "--photos", str(photos[0]), "--mavlink", sitl])
    assert res.exit_code == 0, res.output
    row = next(csv.DictReader(out.open()))
    assert row["status"] == "fix"
    # the GPS that SITL reports is ours: send the fix a few more times (its GPS wants a steady stream)
    conn = mavutil.mavlink_connection(sitl, source_system=1, source_component=191)
    from wildnav.localize import LocalizationResult
    from wildnav.mavlink import gps_input_fields

    r = LocalizationResult("x", "fix", latitude=float(row["latitude"]), longitude=float(row["longitude"]))
    r.extra["sigma_m"] = 2.0
    conn.wait_heartbeat(timeout=5)
    # GPS_RAW_INT (24) at 5 Hz: SITL streams nothing on its own on a fresh link
    conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 24, 200_000, 0, 0, 0, 0, 0)
    end = time.monotonic() + 15.0
    seen = None
    while time.monotonic() < end:
        conn.mav.gps_input_send(**gps_input_fields(r, time.time()))
        msg = conn.recv_match(type="GPS_RAW_INT", blocking=True, timeout=0.2)
        if msg is not None and msg.fix_type >= 3:
            seen = msg
            break
    conn.close()
    assert seen is not None, "SITL never reported a 3D fix from GPS_INPUT"
    assert abs(seen.lat / 1e7 - float(row["latitude"])) <= 1e-7
    assert abs(seen.lon / 1e7 - float(row["longitude"])) <= 1e-7
