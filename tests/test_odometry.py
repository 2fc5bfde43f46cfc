"""Visual odometry (wildnav.odometry): ground velocity from two rendered frames, their attitudes and heights."""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from wildnav.camera import camera_preset
from wildnav.errors import InvalidInputError
from wildnav.geo import GEOD
from wildnav.odometry import (
    CSV_COLUMNS,
    OdometryConfig,
    OdometryFrame,
    VisualOdometry,
    camera_pose,
    ground_velocity,
)
from wildnav.simulate import GeoSource, ViewPose, render_view
from wildnav.telemetry import Telemetry

CAMERA = camera_preset("h20t", 320)


@pytest.fixture(scope="module")
def world(small_world: Path):
    with GeoSource(small_world) as src:
        yield src


def frame(src: GeoSource, lon: float, lat: float, height: float, att: tuple[float, float, float],
          t: float) -> OdometryFrame:  # fmt: skip
    pose = camera_pose(height, att)
    view = ViewPose(lon, lat, height, pose.heading_deg, pose.pitch_deg, pose.roll_deg)
    gray = cv2.cvtColor(render_view(src, CAMERA, view).image, cv2.COLOR_RGB2GRAY)
    return OdometryFrame(t, gray, CAMERA, pose)


def pair(src, height, speed, course, att0, att1, dt=0.2, offset=(0.0, 0.0)):
    lon0, lat0 = src.center_lonlat
    lon, lat = GEOD.fwd(lon0, lat0, offset[0], offset[1])[:2]
    lon1, lat1 = GEOD.fwd(lon, lat, course, speed * dt)[:2]
    return frame(src, lon, lat, height, att0, 0.0), frame(src, lon1, lat1, height, att1, dt)


def truth(speed: float, course: float) -> tuple[float, float]:
    return speed * math.cos(math.radians(course)), speed * math.sin(math.radians(course))


@pytest.mark.parametrize(("height", "speed", "course"), [(60.0, 8.0, 30.0), (25.0, 3.0, 200.0), (100.0, 5.0, 290.0)])
def test_velocity_of_a_moving_tilting_turning_camera(world, height, speed, course):
    a, b = pair(world, height, speed, course, (3.0, -2.0, 40.0), (1.5, -0.5, 44.0))
    vel = ground_velocity(a, b)
    assert vel is not None
    vn, ve = truth(speed, course)
    err = math.hypot(vel.vn - vn, vel.ve - ve)
    assert err < 0.05 * speed + 0.1
    assert err < 3.0 * math.sqrt(2) * vel.sigma_mps  # the sigma is not over-confident
    assert vel.tracks >= 25 and vel.dt_s == pytest.approx(0.2)
    assert vel.vd == pytest.approx(0.0)


def test_a_rotation_in_hover_is_not_taken_for_motion(world):
    """Hovering, the vehicle yaws 8 deg and rolls 4 deg between frames: the image moves, the ground does not."""
    att0, att1 = (0.0, 0.0, 10.0), (4.0, 1.0, 18.0)
    a, b = pair(world, 50.0, 0.0, 0.0, att0, att1)
    vel = ground_velocity(a, b)
    assert vel is not None and math.hypot(vel.vn, vel.ve) < 0.25  # 3.5 m of ground shift from the roll alone
    # the same frames with the first attitude given to both: the rotation reads as metres per second
    wrong = ground_velocity(a, OdometryFrame(b.t, b.gray, b.camera, a.pose))
    assert wrong is not None and math.hypot(wrong.vn, wrong.ve) > 5.0


def test_height_scales_the_velocity_and_its_rate_is_the_down_speed(world):
    a, b = pair(world, 40.0, 4.0, 90.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    low = OdometryFrame(b.t, b.gray, b.camera, camera_pose(39.0, (0.0, 0.0, 0.0)))
    vel = ground_velocity(a, low)
    assert vel is not None and vel.vd == pytest.approx(5.0)  # 1 m lower in 0.2 s
    both = ground_velocity(OdometryFrame(a.t, a.gray, a.camera, camera_pose(80.0, (0.0, 0.0, 0.0))),
                           OdometryFrame(b.t, b.gray, b.camera, camera_pose(80.0, (0.0, 0.0, 0.0))))  # fmt: skip
    assert both is not None and both.ve == pytest.approx(8.0, rel=0.05)  # twice the height: twice the speed


@pytest.mark.parametrize("height", [4.0, 8.0, 200.0])
def test_far_below_and_above_the_imagery_resolution_it_is_right_or_silent(world, height):
    """At 4-8 m the frame's pixels (2-4 cm) are 12-25x finer than the 0.5 m imagery (a smooth, blurred view); at
    200 m a frame pixel covers 2 imagery pixels. Either a velocity within its sigma, or none: never a wrong one."""
    rng = np.random.default_rng(int(height))
    got = 0
    for _ in range(4):
        speed, course = rng.uniform(0.0, 2.0 if height < 20 else 10.0), rng.uniform(0, 360)
        a, b = pair(world, height, speed, course, (rng.normal(0, 2), rng.normal(0, 2), 0.0),
                    (rng.normal(0, 2), rng.normal(0, 2), rng.normal(0, 2)),
                    offset=(rng.uniform(0, 360), rng.uniform(0, 100)))  # fmt: skip
        vel = ground_velocity(a, b)
        if vel is None:
            continue
        got += 1
        vn, ve = truth(speed, course)
        assert math.hypot(vel.vn - vn, vel.ve - ve) < 3.0 * math.sqrt(2) * vel.sigma_mps + 0.05
    if height >= 8.0:
        assert got >= 1  # the test checks something: at 8 m and 200 m some pairs do give a velocity


def test_featureless_ground_gives_no_velocity():
    rng = np.random.default_rng(0)
    flat = np.clip(90 + rng.normal(0, 1.0, (240, 320)), 0, 255).astype(np.uint8)  # water: sensor noise only
    shifted = np.roll(flat, 3, axis=1)
    pose = camera_pose(30.0, (0.0, 0.0, 0.0))
    assert ground_velocity(OdometryFrame(0.0, flat, CAMERA, pose), OdometryFrame(0.2, shifted, CAMERA, pose)) is None
    assert ground_velocity(OdometryFrame(0.0, flat, CAMERA, pose), OdometryFrame(0.0, flat, CAMERA, pose)) is None


def test_rate_is_checked():
    with pytest.raises(InvalidInputError, match="--vo-rate"):
        OdometryConfig(rate_hz=100.0)


class MovingCamera:
    """A camera on a vehicle flying north-east at 4 m/s, 50 m up: frames rendered at the time they are read."""

    def __init__(self, src: GeoSource, t0: float) -> None:
        self.src, self.t0 = src, t0
        self.lon0, self.lat0 = src.center_lonlat

    def odometry_frame(self, width: int) -> tuple[float, np.ndarray] | None:
        t = time.time()
        lon, lat = GEOD.fwd(self.lon0, self.lat0, 45.0, 4.0 * (t - self.t0))[:2]
        cam = CAMERA.scaled(width / CAMERA.width)
        image = render_view(self.src, cam, ViewPose(lon, lat, 50.0, 0.0, -90.0, 0.0)).image
        return t, cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def test_the_thread_sends_the_velocity_and_writes_its_csv(world, tmp_path):
    tel = Telemetry(max_age_s=5.0)
    t0 = time.time()
    for k in range(100):  # level, heading north, 50 m up, for the next 10 s
        tel.add("attitude", t0 - 1.0 + 0.1 * k, 0.0, 0.0, 0.0)
        tel.add("relative_alt", t0 - 1.0 + 0.1 * k, 50.0)
    sent = []
    vo = VisualOdometry(MovingCamera(world, t0), lambda size: CAMERA.scaled(size[0] / CAMERA.width), tel,
                        sent.append, config=OdometryConfig(rate_hz=5.0), mount="gimbal",
                        csv_path=tmp_path / "vo.csv").start()  # fmt: skip
    deadline = time.monotonic() + 30.0  # a loaded machine may be slow: wait for the count, not a fixed time
    while len(sent) < 4 and time.monotonic() < deadline:
        time.sleep(0.1)
    vo.close()
    assert len(sent) >= 4 and vo.estimates == len(sent)
    vn = np.median([v.vn for v in sent])
    ve = np.median([v.ve for v in sent])
    assert vn == pytest.approx(4.0 / math.sqrt(2), abs=0.3) and ve == pytest.approx(4.0 / math.sqrt(2), abs=0.3)
    with (tmp_path / "vo.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == len(sent)
    assert float(rows[0]["height_m"]) == pytest.approx(50.0)


def test_a_frame_without_telemetry_is_skipped(world):
    sent = []
    vo = VisualOdometry(MovingCamera(world, time.time()), lambda size: CAMERA, Telemetry(), sent.append)
    prev, vel = vo.step(None)
    assert prev is None and vel is None
