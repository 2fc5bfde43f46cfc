"""Flat-ground pinhole geometry: conventions and round trips."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wildnav.camera import (
    CameraModel,
    CameraPose,
    camera_preset,
    footprint,
    ground_to_image,
    homography_ground_to_image,
    image_to_ground,
    nadir_pixel,
)
from wildnav.errors import InvalidInputError

CAM = CameraModel.from_diagonal_fov(1024, 768, 82.9)


def test_nadir_heading_zero_has_north_up():
    pose = CameraPose(0.0, 0.0, 120.0, heading_deg=0.0)
    uv = ground_to_image(CAM, pose, np.array([0.0, 0.0, 10.0]), np.array([0.0, 10.0, 0.0]))
    assert uv[0] == pytest.approx([512, 384])
    assert uv[1][1] < 384 and uv[1][0] == pytest.approx(512)  # north point is above centre
    assert uv[2][0] > 512 and uv[2][1] == pytest.approx(384)  # east point is right of centre


def test_heading_90_puts_north_on_the_left():
    pose = CameraPose(0.0, 0.0, 120.0, heading_deg=90.0)
    north = ground_to_image(CAM, pose, np.array([0.0]), np.array([10.0]))[0]
    east = ground_to_image(CAM, pose, np.array([10.0]), np.array([0.0]))[0]
    assert north[0] < 512 and north[1] == pytest.approx(384)
    assert east[1] < 384 and east[0] == pytest.approx(512)


def test_forward_tilt_and_roll_move_the_principal_ray():
    alt = 100.0
    tilted = CameraPose(0.0, 0.0, alt, heading_deg=0.0, pitch_deg=-80.0)
    g = image_to_ground(CAM, tilted, np.array([CAM.cx]), np.array([CAM.cy]))[0]
    assert g[1] == pytest.approx(alt * math.tan(math.radians(10)), rel=1e-9) and g[0] == pytest.approx(0)
    rolled = CameraPose(0.0, 0.0, alt, heading_deg=0.0, roll_deg=5.0)
    g = image_to_ground(CAM, rolled, np.array([CAM.cx]), np.array([CAM.cy]))[0]
    assert g[0] == pytest.approx(alt * math.tan(math.radians(5)), rel=1e-9)


def test_nadir_pixel_sees_the_point_below():
    pose = CameraPose(5.0, -3.0, 120.0, heading_deg=33.0, pitch_deg=-84.0, roll_deg=2.0)
    u, v = nadir_pixel(CAM, pose.pitch_deg, pose.roll_deg)
    g = image_to_ground(CAM, pose, np.array([u]), np.array([v]))[0]
    assert g == pytest.approx([5.0, -3.0], abs=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-500, 500),
    st.floats(-500, 500),
    st.floats(30, 500),
    st.floats(0, 360),
    st.floats(-100, -80),
    st.floats(-8, 8),
    st.floats(0, 1024),
    st.floats(0, 768),
)
def test_image_ground_round_trip(e, n, alt, heading, pitch, roll, u, v):
    pose = CameraPose(e, n, alt, heading, pitch, roll)
    g = image_to_ground(CAM, pose, np.array([u]), np.array([v]))
    uv = ground_to_image(CAM, pose, g[:, 0], g[:, 1])[0]
    assert uv == pytest.approx([u, v], abs=1e-6)
    h = homography_ground_to_image(CAM, pose)
    p = h @ np.array([g[0, 0], g[0, 1], 1.0])
    assert p[:2] / p[2] == pytest.approx([u, v], abs=1e-6)


def test_footprint_size_matches_field_of_view():
    cam = camera_preset("h20t")
    fp = footprint(cam, CameraPose(0, 0, 120.0))
    diag = np.linalg.norm(fp[2] - fp[0])
    assert diag == pytest.approx(2 * 120 * math.tan(math.radians(82.9 / 2)), rel=1e-9)
    assert cam.nadir_gsd_m(120.0) == pytest.approx(diag / math.hypot(cam.width, cam.height), rel=1e-9)


def test_focal_35mm_equivalent_matches_fov():
    cam = CameraModel.from_focal_35mm(4000, 3000, 24.0)
    assert cam.diagonal_fov_deg == pytest.approx(2 * math.degrees(math.atan(43.2666 / 48)), abs=0.01)


def test_bad_camera_inputs_are_errors():
    with pytest.raises(InvalidInputError):
        camera_preset("nope")
    with pytest.raises(InvalidInputError):
        CameraModel.from_diagonal_fov(100, 100, 0.0)
    with pytest.raises(InvalidInputError):
        nadir_pixel(CAM, pitch_deg=0.0)
