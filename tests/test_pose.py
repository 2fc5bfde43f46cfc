"""Camera pose from a photo-to-ground homography."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wildnav.camera import CameraModel, CameraPose, homography_ground_to_image, image_to_ground
from wildnav.pose import pose_from_homography

CAM = CameraModel.from_diagonal_fov(1024, 768, 82.9)


@settings(max_examples=300, deadline=None)
@given(
    st.floats(-300, 300),
    st.floats(-300, 300),
    st.floats(40, 400),
    st.floats(0, 360),
    st.floats(-105, -75),
    st.floats(-10, 10),
)
def test_exact_homography_gives_the_exact_pose(e, n, alt, heading, pitch, roll):
    pose = CameraPose(e, n, alt, heading, pitch, roll)
    h_img_to_ground = np.linalg.inv(homography_ground_to_image(CAM, pose))
    got = pose_from_homography(h_img_to_ground * 3.7, CAM)  # any scale
    assert got is not None
    assert (got.x, got.y, got.height) == pytest.approx((e, n, alt), abs=1e-6 * max(1.0, alt))
    tilt = np.degrees(np.arccos(np.cos(np.radians(pitch + 90)) * np.cos(np.radians(roll))))
    assert got.tilt_deg == pytest.approx(tilt, abs=1e-6)
    assert np.allclose(got.rotation, pose.R.T, atol=1e-9)


def test_noisy_correspondences_recover_an_unrecorded_tilt():
    """2.5 deg of tilt the metadata does not know moves the nadir by ~5 m; the homography finds it to < 1 m."""
    import cv2

    rng = np.random.default_rng(0)
    pose = CameraPose(10.0, -20.0, 120.0, heading_deg=37.0, pitch_deg=-92.0, roll_deg=1.5)
    u = rng.uniform(0, CAM.width, 400)
    v = rng.uniform(0, CAM.height, 400)
    ground = image_to_ground(CAM, pose, u, v)
    noisy = np.column_stack([u, v]) + rng.normal(0, 0.5, (400, 2))
    h, _ = cv2.findHomography(noisy, ground, 0)
    got = pose_from_homography(h, CAM)
    assert got is not None
    assert np.hypot(got.x - 10.0, got.y + 20.0) < 1.0
    assert got.height == pytest.approx(120.0, rel=0.02)
    nadir_assumed = image_to_ground(CAM, pose, np.array([CAM.cx]), np.array([CAM.cy]))[0]
    assert np.hypot(nadir_assumed[0] - 10.0, nadir_assumed[1] + 20.0) > 4.0  # what assuming nadir would cost


@pytest.mark.parametrize("h", [np.zeros((3, 3)), np.full((3, 3), np.nan), np.eye(2)])
def test_degenerate_homographies_give_none(h):
    assert pose_from_homography(h, CAM) is None


def test_a_camera_below_the_plane_is_rejected():
    pose = CameraPose(0.0, 0.0, 100.0)
    flip = np.diag([1.0, -1.0, 1.0])  # a mirror image: no proper rotation explains it
    h = np.linalg.inv(homography_ground_to_image(CAM, pose)) @ flip
    assert pose_from_homography(h, CAM) is None


@pytest.mark.parametrize(("pitch", "roll", "tilt"), [(-90.0, 0.0, 0.0), (-85.0, 0.0, 5.0), (-65.0, 0.0, 25.0),
                                                     (-90.0, 10.0, 10.0)])
def test_perspective_tilt_reads_the_tilt_off_the_homography(pitch: float, roll: float, tilt: float) -> None:
    from wildnav.camera import CameraModel, CameraPose, homography_ground_to_image
    from wildnav.pose import perspective_tilt_deg

    cam = CameraModel.from_diagonal_fov(1024, 768, 82.9)
    h = np.linalg.inv(homography_ground_to_image(cam, CameraPose(10.0, 20.0, 120.0, 37.0, pitch, roll)))
    assert perspective_tilt_deg(h, 1024, 768, cam.fx) == pytest.approx(tilt, abs=0.05)
    if tilt:  # a focal length 30 % off still tells an oblique camera from a straight-down one
        assert tilt < perspective_tilt_deg(h, 1024, 768, 1.3 * cam.fx) < 1.35 * tilt
