"""Units of the MAVLink feature: GPS time, yaw encoding, GPS_INPUT fields, telemetry matching, camera models."""

from __future__ import annotations

import json
import math
from datetime import datetime, timezone

import pytest

from wildnav.errors import InvalidInputError
from wildnav.framesource import camera_fields, load_camera_spec, parse_source
from wildnav.localize import LocalizationResult
from wildnav.mavlink import (
    IGNORE_ALT,
    IGNORE_HORIZ_ACCURACY,
    IGNORE_VEL_HORIZ,
    IGNORE_VEL_VERT,
    gps_input_fields,
    gps_week_ms,
    parse_url,
    yaw_cdeg,
)
from wildnav.metadata import PhotoMetadata
from wildnav.telemetry import Telemetry, fill_metadata


def test_gps_week_and_ms():
    # GPS week 1930 began on Sunday 2017-01-01 00:00 UTC; GPS time was then UTC + 18 s
    t = datetime(2017, 1, 1, tzinfo=timezone.utc).timestamp()
    assert gps_week_ms(t) == (1930, 18_000)
    assert gps_week_ms(t + 604_800 - 18.0) == (1931, 0)
    assert gps_week_ms(t + 3 * 86400 + 0.1234) == (1930, 3 * 86_400_000 + 18_123)


@pytest.mark.parametrize(("heading", "cdeg"), [(None, 0), (0.0, 36000), (359.996, 36000), (90.0, 9000),
                                               (-90.0, 27000), (123.456, 12346), (float("nan"), 0)])  # fmt: skip
def test_yaw_centidegrees_with_36000_for_north(heading, cdeg):
    assert yaw_cdeg(heading) == cdeg


def test_gps_input_fields_of_a_fix_and_a_no_fix():
    r = LocalizationResult("a.jpg", "fix", latitude=60.123456789, longitude=-22.98765432, heading_deg=45.0)
    r.extra.update(sigma_m=4.5, speed_mps=10.0, course_deg=90.0)
    f = gps_input_fields(r, 1.7e9, gps_id=1, alt_msl_m=123.4)
    assert (f["lat"], f["lon"], f["fix_type"], f["gps_id"], f["yaw"]) == (601234568, -229876543, 3, 1, 4500)
    assert f["horiz_accuracy"] == 4.5 and math.isclose(f["hdop"], 1.5)
    assert math.isclose(f["ve"], 10.0) and abs(f["vn"]) < 1e-9 and f["alt"] == 123.4
    assert not f["ignore_flags"] & (IGNORE_ALT | IGNORE_VEL_HORIZ | IGNORE_HORIZ_ACCURACY)
    assert f["ignore_flags"] & IGNORE_VEL_VERT
    assert f["time_usec"] == 1_700_000_000_000_000
    r.extra.pop("speed_mps")
    f = gps_input_fields(r, 1.7e9)
    assert f["ignore_flags"] & IGNORE_VEL_HORIZ and f["ignore_flags"] & IGNORE_ALT
    n = gps_input_fields(LocalizationResult("b.jpg", "no_fix:few_matches"), 1.7e9)
    assert (n["fix_type"], n["ignore_flags"], n["lat"], n["satellites_visible"]) == (1, 255, 0, 0)


def test_telemetry_interpolates_yaw_on_the_short_arc_and_respects_max_age():
    tel = Telemetry(max_age_s=0.5)
    tel.add("attitude", 100.0, 0.0, 2.0, 350.0)
    tel.add("attitude", 101.0, 2.0, 4.0, 10.0)
    roll, pitch, yaw = tel.at("attitude", 100.5)
    assert math.isclose(roll, 1.0) and math.isclose(pitch, 3.0) and math.isclose(yaw % 360.0, 0.0, abs_tol=1e-9)
    assert tel.at("attitude", 101.4)[2] == 10.0  # past the newest, within the age
    assert tel.at("attitude", 101.6) is None and tel.at("attitude", 99.4) is None
    tel.add("attitude", 110.0, 0.0, 0.0, 0.0)
    assert tel.at("attitude", 105.0) is None  # a gap (link loss) is not bridged
    tel.add("attitude", 100.75, 9.0, 9.0, 9.0)  # out of order: kept sorted
    assert tel.at("attitude", 100.75) == (9.0, 9.0, 9.0)


def test_telemetry_time_base_follows_the_autopilot_clock():
    tel = Telemetry()
    assert tel.stamp(5000, arrival_s=1000.05) == pytest.approx(1000.05)  # offset 995.05
    assert tel.stamp(5100, arrival_s=1000.30) == pytest.approx(1000.15)  # a late arrival: jitter removed
    assert tel.stamp(5200, arrival_s=1000.20) == pytest.approx(1000.20)  # the fastest arrival sets the offset
    assert tel.stamp(100, arrival_s=1010.0) == pytest.approx(1010.0)  # the autopilot rebooted


def test_height_prefers_the_rangefinder_then_terrain_then_home():
    tel = Telemetry()
    tel.add("relative_alt", 10.0, 80.0)
    assert tel.height_at(10.0) == (80.0, "GLOBAL_POSITION_INT")
    tel.add("terrain", 10.0, 77.0)
    assert tel.height_at(10.0) == (77.0, "ALTITUDE")
    tel.add("range", 10.0, 76.0)
    tel.add("attitude", 10.0, 0.0, 60.0, 0.0)
    h, src = tel.height_at(10.0)
    assert src == "DISTANCE_SENSOR" and math.isclose(h, 38.0)  # slant range x cos(tilt)


def test_fill_metadata_fills_only_what_is_missing():
    tel = Telemetry()
    tel.add("attitude", 5.0, 3.0, 4.0, 200.0)
    tel.add("relative_alt", 5.0, 90.0)
    bare = PhotoMetadata(path="f.png", width=320, height=240)
    meta, src = fill_metadata(bare, tel, 5.0)
    assert (src.heading, src.attitude, src.height) == ("mavlink", "mavlink", "mavlink")
    assert meta.heading_deg == 200.0 and meta.altitude_m == 90.0
    assert meta.camera_pitch_deg == -86.0 and meta.camera_roll_deg == -3.0  # fixed mount: nose up tilts forward
    meta, src = fill_metadata(bare, tel, 5.0, mount="gimbal")
    assert src.attitude == "none" and meta.camera_pitch_deg == -90.0 and meta.heading_deg == 200.0
    dji = PhotoMetadata(path="d.jpg", width=320, height=240, gimbal_yaw_deg=10.0, gimbal_pitch_deg=-90.0,
                        relative_altitude_m=50.0)  # fmt: skip
    meta, src = fill_metadata(dji, tel, 5.0)
    assert (src.heading, src.attitude, src.height) == ("xmp", "xmp", "xmp") and meta == dji
    meta, src = fill_metadata(bare, tel, 50.0)  # telemetry too old
    assert (src.heading, src.attitude, src.height) == ("none", "none", "none") and meta == bare


def test_camera_models(tmp_path):
    f35 = load_camera_spec("h20t")["focal_35mm"]
    cam = PhotoMetadata(path="x", width=640, height=480, **camera_fields({"focal_35mm": f35}, 640)).camera()
    assert math.isclose(cam.diagonal_fov_deg, 82.9, abs_tol=1e-6)
    spec = tmp_path / "cam.json"
    spec.write_text(json.dumps({"focal_length_mm": 4.5, "sensor_width_mm": 6.4}))
    cam = PhotoMetadata(path="x", width=640, height=480, **camera_fields(load_camera_spec(str(spec)), 640)).camera()
    assert math.isclose(cam.fx, 4.5 * 640 / 6.4)
    spec.write_text(json.dumps({"focal_length_mm": -1, "sensor_width_mm": 6.4}))
    with pytest.raises(InvalidInputError, match="positive"):
        load_camera_spec(str(spec))
    spec.write_text("{}")
    with pytest.raises(InvalidInputError, match="give focal_length_mm"):
        load_camera_spec(str(spec))


def test_sources_and_urls():
    assert parse_source("0") == 0 and parse_source("rtsp://cam/1") == "rtsp://cam/1"
    assert parse_url("udpin:0.0.0.0:14551") == ("udpin:0.0.0.0:14551", None)
    assert parse_url("/dev/ttyAMA0,921600") == ("/dev/ttyAMA0", 921600)
    assert parse_url("/dev/ttyACM0") == ("/dev/ttyACM0", 57600)
    for bad in ("", "http://x", "tcp:host", "/dev/tty,fast"):
        with pytest.raises(InvalidInputError):
            parse_url(bad)


def test_track_of_frames_half_a_second_apart_has_the_true_speed():
    from wildnav.geo import GEOD
    from wildnav.tracking import FlightTracker

    tracker = FlightTracker(0.25, track=True, max_speed_mps=30.0, time_resolution_s=0.01)
    lon, lat = 22.3, 60.4
    speed = None
    for i in range(6):  # 5 m north every 0.5 s: 10 m/s
        lo, la, _ = GEOD.fwd(lon, lat, 0.0, 5.0 * i)
        r = LocalizationResult(f"f{i}", "fix", latitude=la, longitude=lo)
        tracker.process(r, 1000.0 + 0.5 * i)
        speed = r.extra.get("speed_mps")
    assert speed == pytest.approx(10.0, rel=0.05)
    assert gps_input_fields(r, 1.7e9)["vn"] == pytest.approx(10.0, rel=0.05)


def test_a_tcp_link_reopens_by_itself_after_the_peer_restarts():
    import time

    from tests.mavlink.mavkit import AutopilotPeer
    from wildnav.mavlink import MavlinkLink

    def wait(cond, timeout_s):
        end = time.monotonic() + timeout_s
        while not cond() and time.monotonic() < end:
            time.sleep(0.05)
        return cond()

    peer = AutopilotPeer(tcp=True, yaw_deg=30.0).start()
    fix = LocalizationResult("a", "fix", latitude=60.0, longitude=22.0)
    with MavlinkLink(peer.url) as link:
        try:
            assert wait(lambda: link.telemetry.latest("attitude") is not None, 5.0)
            peer.stop()  # the autopilot goes away: the TCP peer closes
            assert wait(lambda: not link.connected, 6.0)
            link.publish(fix, time.time())  # never raises nor blocks while the link is down
            peer.start()
            assert wait(lambda: link.stats.reconnects >= 1 and link.connected, 10.0)
            t = time.time()
            assert wait(lambda: (link.telemetry.latest("attitude") or (0,))[0] > t, 3.0)
            link.publish(fix, time.time())
            assert wait(lambda: bool(peer.messages("GPS_INPUT")), 3.0)
        finally:
            peer.stop()


def test_global_position_sensor_for_px4():
    import time

    from tests.mavlink.mavkit import AutopilotPeer
    from wildnav.mavlink import MavlinkLink

    fix = LocalizationResult("a", "fix", latitude=60.1234567, longitude=22.7654321)
    fix.extra["sigma_m"] = 2.5
    with AutopilotPeer() as peer, MavlinkLink(peer.url, message="global_position_sensor", gps_id=3) as link:
        assert link.wait_for_autopilot(3.0)
        t = time.time() - 0.4  # the photo was taken 0.4 s ago
        link.publish(fix, t)
        link.publish(LocalizationResult("b", "no_fix:few_matches"), t)
        end = time.monotonic() + 3.0
        while len(peer.messages("GLOBAL_POSITION_SENSOR")) < 2 and time.monotonic() < end:
            time.sleep(0.02)
        got = [r.msg for r in peer.messages("GLOBAL_POSITION_SENSOR")]
    assert len(got) == 2
    m = got[0]
    assert (m.lat, m.lon, m.id, m.source, m.flags, m.target_system) == (601234567, 227654321, 3, 2, 0, 1)
    assert m.eph == 2.5 and math.isnan(m.epv) and m.alt == 180.0
    assert 0.35e6 <= m.processing_time <= 1.5e6  # capture to sending, in us
    assert got[1].flags == 1 and got[1].lat == 0  # a no_fix: GLOBAL_POSITION_UNHEALTHY, no position
