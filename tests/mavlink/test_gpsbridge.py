"""The GPS_INPUT bridge between fixes (wildnav.gpsbridge), the telemetry it reads, and the SITL camera."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from wildnav.errors import InvalidInputError
from wildnav.geo import distance_m
from wildnav.gpsbridge import BridgeConfig, GpsBridge
from wildnav.localize import LocalizationResult
from wildnav.mavlink import FIX_3D, FIX_NONE, IGNORE_VEL_HORIZ, gps_week_ms
from wildnav.telemetry import Telemetry

LAT, LON = 60.4, 22.3


def _link(tel: Telemetry) -> SimpleNamespace:
    return SimpleNamespace(telemetry=tel, sent=[], send_gps_input=lambda f: None)


def _fix(sigma: float = 0.5, speed: float | None = None, course: float | None = None) -> LocalizationResult:
    r = LocalizationResult("f", "fix", latitude=LAT, longitude=LON, heading_deg=90.0)
    r.extra.update(sigma_m=sigma, speed_mps=speed, course_deg=course)
    return r


def test_telemetry_displacement_integrates_the_velocity() -> None:
    tel = Telemetry(max_age_s=1.0)
    for i in range(21):  # 2 s at 10 Hz: north 3 m/s, east accelerating 0 -> 2 m/s
        tel.add("velocity", 100.0 + i * 0.1, 3.0, i * 0.1)
    n, e = tel.displacement(100.0, 102.0)
    assert n == pytest.approx(6.0, abs=1e-6)
    assert e == pytest.approx(2.0, abs=1e-6)  # the area under 0 -> 2 m/s over 2 s
    assert tel.displacement(200.0, 201.0) is None  # no sample near the span


def test_autopilot_clock_drives_gps_week_ms() -> None:
    tel = Telemetry()
    assert tel.autopilot_time(1000.0) == 1000.0  # no SYSTEM_TIME yet: the wall clock
    tel.set_autopilot_clock(1.7e9, 1000.0)
    assert tel.autopilot_time(1002.5) == pytest.approx(1.7e9 + 2.5)
    bridge = GpsBridge(_link(tel), BridgeConfig(velocity="none"))
    bridge.update(_fix(), 1002.0)
    f = bridge.estimate(1002.5)
    assert (f["time_week"], f["time_week_ms"]) == gps_week_ms(1.7e9 + 2.5)


def test_bridge_propagates_with_the_autopilot_velocity_and_grows_its_accuracy() -> None:
    tel = Telemetry(max_age_s=1.0)
    for i in range(40):
        tel.add("velocity", 10.0 + i * 0.1, 0.0, 5.0)  # 5 m/s east
        tel.add("alt_msl", 10.0 + i * 0.1, 145.0)
    bridge = GpsBridge(_link(tel), BridgeConfig())
    assert bridge.estimate(10.0)["fix_type"] == FIX_NONE  # no fix yet: NO_FIX, never a made-up position
    assert bridge.update(_fix(sigma=0.5), 11.0)
    a, b = bridge.estimate(11.0), bridge.estimate(13.0)
    assert a["fix_type"] == b["fix_type"] == FIX_3D
    moved = distance_m(a["lon"] / 1e7, a["lat"] / 1e7, b["lon"] / 1e7, b["lat"] / 1e7)
    assert moved == pytest.approx(10.0, abs=0.05)  # 2 s at 5 m/s
    assert b["lon"] > a["lon"] and abs(b["lat"] - a["lat"]) <= 1
    assert a["horiz_accuracy"] == pytest.approx(math.hypot(0.5, 1.0), rel=1e-6)  # the sigma and the floor
    assert b["horiz_accuracy"] == pytest.approx(math.sqrt(0.25 + (0.3 * 2) ** 2 + 1.0), rel=1e-6)
    assert b["hdop"] == pytest.approx(b["horiz_accuracy"] / 3.0)
    # the 4th message from one fix: sqrt(4) x (sigma and floor), the age term once
    c = bridge.estimate(13.0, repeat=4)
    assert c["horiz_accuracy"] == pytest.approx(math.sqrt(4 * (0.25 + 1.0) + (0.3 * 2) ** 2), rel=1e-6)
    assert (c["lat"], c["lon"]) == (b["lat"], b["lon"])
    assert b["alt"] == pytest.approx(145.0) and b["ignore_flags"] & IGNORE_VEL_HORIZ
    assert not bridge.update(_fix(), 10.5)  # an older photo finishing late does not replace the newer fix
    assert bridge.estimate(11.0 + 31.0)["fix_type"] == FIX_NONE  # past max_coast_s


def test_bridge_track_propagation_and_velocity_fields() -> None:
    tel = Telemetry()
    bridge = GpsBridge(_link(tel), BridgeConfig(velocity="track", send_velocity=True))
    bridge.update(_fix(speed=4.0, course=0.0), 50.0)
    f0, f1 = bridge.estimate(50.0), bridge.estimate(51.5)
    moved = distance_m(f0["lon"] / 1e7, f0["lat"] / 1e7, f1["lon"] / 1e7, f1["lat"] / 1e7)
    assert moved == pytest.approx(6.0, abs=0.05)
    assert f1["lat"] > f0["lat"]
    assert (f1["vn"], f1["ve"]) == pytest.approx((4.0, 0.0), abs=1e-9)
    assert not f1["ignore_flags"] & IGNORE_VEL_HORIZ


@pytest.mark.parametrize(("kw", "match"), [({"velocity": "ekf"}, "--mavlink-velocity"), ({"rate_hz": 0.1}, "rate")])
def test_bridge_config_is_checked(kw: dict, match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        BridgeConfig(**kw)


def test_sim_camera_renders_the_true_pose(small_world: Path) -> None:
    from wildnav.camera import camera_preset
    from wildnav.framesource import load_camera_spec
    from wildnav.simcamera import SimCamera, camera_from_spec
    from wildnav.simulate import GeoSource

    spec = load_camera_spec("h20t")
    cam = camera_from_spec(spec, (320, 240))
    assert cam.diagonal_fov_deg == pytest.approx(camera_preset("h20t").diagonal_fov_deg, abs=0.1)
    with GeoSource(small_world) as src:
        lon, lat = src.center_lonlat
    tel = Telemetry(max_age_s=5.0)
    sim = SimCamera(f"sim:{small_world}", cam, tel, mount="gimbal", photometric="none").start()
    try:
        assert sim.newest(0, timeout_s=0.05) is None  # no SIMSTATE yet
        msg = SimpleNamespace(get_type=lambda: "SIMSTATE", lat=round(lat * 1e7), lng=round(lon * 1e7), roll=0.0,
                              pitch=0.0, yaw=math.radians(30.0))
        sim.on_message(msg)
        assert sim.newest(0, timeout_s=0.05) is None  # no height yet: nothing to photograph
        tel.add("relative_alt", tel.stamp(None), 60.0)
        sim.on_message(msg)
        frame = sim.newest(0, timeout_s=1.0)
        assert frame is not None and frame.image.shape == (240, 320, 3)
        assert np.count_nonzero(frame.image) > 0.9 * frame.image.size
        assert sim.newest(frame.index, timeout_s=0.05) is None  # the same pose is not photographed twice
    finally:
        sim.stop()
    with pytest.raises(InvalidInputError, match="does not exist"):
        SimCamera("sim:/nonexistent.tif", cam, tel)


def test_bridge_thread_weighs_the_repeats_of_one_fix_down_and_starts_again_on_a_new_one() -> None:
    import itertools
    import time

    sent: list[dict] = []
    link = SimpleNamespace(telemetry=Telemetry(), send_gps_input=sent.append)
    bridge = GpsBridge(link, BridgeConfig(rate_hz=50.0, velocity="none", velocity_sigma_mps=0.0, lag_s=0.0))
    bridge.update(_fix(sigma=2.0), time.time())
    bridge.start()
    try:
        deadline = time.time() + 5.0
        while len(sent) < 5 and time.time() < deadline:
            time.sleep(0.01)
        first = list(sent[:5])
        bridge.update(_fix(sigma=2.0), time.time())
        n = len(sent)
        while len(sent) < n + 2 and time.time() < deadline:
            time.sleep(0.01)
    finally:
        bridge.close()
    acc = [f["horiz_accuracy"] for f in first]
    base = math.hypot(2.0, 1.0)
    assert acc[0] == pytest.approx(base, rel=1e-6)
    assert acc[4] == pytest.approx(math.sqrt(5) * base, rel=1e-6)  # the 5th message from one fix: sqrt(5) x
    assert all(b > a for a, b in itertools.pairwise(acc))
    assert sent[n + 1]["horiz_accuracy"] <= math.sqrt(2) * base + 1e-9  # a new fix starts again (1st or 2nd)


def test_mavlink_repeats_option_maps_to_the_bridge_and_is_checked() -> None:
    from wildnav.flight import MavlinkOptions, bridge_config

    assert bridge_config(MavlinkOptions("udpout:127.0.0.1:14550"), 5.0).repeat_inflation
    assert not bridge_config(MavlinkOptions("udpout:127.0.0.1:14550", repeats="equal"), 5.0).repeat_inflation
    with pytest.raises(InvalidInputError, match="--mavlink-repeats"):
        bridge_config(MavlinkOptions("udpout:127.0.0.1:14550", repeats="double"), 5.0)
