"""The speed levers of the localizer keep its geometry exact: pixel frames, caps, reduced decode, track stop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from tests.localize.localize_synth import GSD, Raster, render_view, truth_lonlat
from wildnav.acceptance import project
from wildnav.accuracy import result_sigma_m
from wildnav.camera import CameraModel, CameraPose
from wildnav.features.base import Features
from wildnav.geo import GEOD, distance_m
from wildnav.localize import Localizer, Prior, canvas_scale_cap, localize_file, make_view
from wildnav.localize.ranking import coarse_windows
from wildnav.metadata import PhotoMetadata
from wildnav.photos import load_photo
from wildnav.tracking import FlightTracker, Track, prior_disc

CAM = CameraModel.from_diagonal_fov(640, 480, 80.0)
F35 = CAM.fx / np.hypot(CAM.width, CAM.height) * np.hypot(36, 24)


def _meta(pose: CameraPose, name: str = "view.jpg") -> PhotoMetadata:
    return PhotoMetadata(
        name,
        CAM.width,
        CAM.height,
        focal_35mm=F35,
        relative_altitude_m=pose.altitude_m,
        gimbal_yaw_deg=pose.heading_deg,
        gimbal_pitch_deg=pose.pitch_deg,
        gimbal_roll_deg=pose.roll_deg,
    )


@pytest.mark.parametrize("rotation", [90.0, 37.0, 180.0, 251.0])
def test_rotated_view_keeps_pixel_centres_where_its_affine_says(rotation):
    img = np.zeros((60, 80, 3), np.uint8)
    img[20, 30] = 255  # the pixel whose centre is (30.5, 20.5) in the corner-origin frame of keypoints
    v = make_view(img, rotation, 1.0)
    g = v.image[..., 0].astype(float)
    ys, xs = np.mgrid[: g.shape[0], : g.shape[1]]
    centroid = np.array([(g * (xs + 0.5)).sum(), (g * (ys + 0.5)).sum()]) / g.sum()
    expected = project(v.affine, np.array([[30.5, 20.5]]))[0]
    assert np.allclose(centroid, expected, atol=0.1)  # was off by up to 0.7 px before the half-pixel fix


@pytest.mark.parametrize("rotation", [0.0, 30.0, 45.0, 90.0, 200.0])
def test_canvas_cap_bounds_the_rotated_canvas(rotation):
    img = np.zeros((768, 1024, 3), np.uint8)
    cap = 160_000
    s = canvas_scale_cap(1024, 768, rotation, cap)
    v = make_view(img, rotation, s)
    assert v.image.shape[0] * v.image.shape[1] <= cap * 1.02
    assert v.image.shape[0] * v.image.shape[1] >= cap * 0.95  # the cap is used, not undershot
    assert canvas_scale_cap(1024, 768, rotation, 0) == math.inf


def test_coarse_windows_keep_only_photo_keypoints_that_land_on_the_tile():
    rng = np.random.default_rng(3)
    n = 400
    tile_xy = rng.uniform(0, 1000, (n, 2)).astype(np.float32)
    desc = rng.normal(size=(n, 64)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    tile = Features(tile_xy, np.linspace(1, 0, n).astype(np.float32), desc, (1000, 1000))
    # the photo sees x in [600, 1400) of the tile's frame (half of it off the tile) at half the scale
    inside = tile_xy[:, 0] >= 600
    extra = 150
    off_xy = np.column_stack([rng.uniform(1000, 1400, extra), rng.uniform(0, 1000, extra)])
    off_desc = rng.normal(size=(extra, 64)).astype(np.float32)
    off_desc /= np.linalg.norm(off_desc, axis=1, keepdims=True)
    photo_xy = np.vstack([(tile_xy[inside] - [600, 0]) / 2.0, (off_xy - [600, 0]) / 2.0]).astype(np.float32)
    photo_desc = np.vstack([desc[inside], off_desc])
    m = len(photo_xy)
    photo = Features(photo_xy, np.linspace(1, 0, m).astype(np.float32), photo_desc, (400, 500))
    both = coarse_windows(photo, tile, photo_margin=0.05)
    assert both is not None
    photo_keep, tile_keep = both.photo_keep, both.tile_keep
    assert len(both.photo_idx) == len(both.tile_idx) >= 8
    assert np.allclose(photo_xy[both.photo_idx] * 2 + [600, 0], tile_xy[both.tile_idx], atol=1e-3)  # true pairs
    n_in = int(inside.sum())
    assert photo_keep[:n_in].all()  # every photo keypoint over the tile is kept
    mapped_x = photo_xy[n_in:, 0] * 2 + 600
    assert not photo_keep[n_in:][mapped_x > 1050].any()  # those beyond the tile (and margin) are dropped
    assert tile_keep[inside].all() and tile_keep.sum() < n  # the tile side keeps the part the photo covers


def test_reduced_jpeg_decode_keeps_full_size_metadata(tmp_path):
    rng = np.random.default_rng(0)
    arr = (rng.random((600, 800, 3)) * 255).astype(np.uint8)
    path = tmp_path / "big.jpg"
    Image.fromarray(arr).save(path, quality=90)
    full, meta_full = load_photo(path)
    small, meta = load_photo(path, min_long_side=190)
    assert full.shape == (600, 800, 3)
    assert small.shape == (150, 200, 3)  # 1/4: the smallest DCT scale whose long side is >= 190
    assert (meta.width, meta.height) == (meta_full.width, meta_full.height) == (800, 600)
    # the reduced decode is the block average of the full one (corner-aligned): same picture
    avg = full.astype(float).reshape(150, 4, 200, 4, 3).mean(axis=(1, 3))
    assert np.abs(small.astype(float) - avg).mean() < 6.0
    png = tmp_path / "big.png"
    Image.fromarray(arr).save(png)
    assert load_photo(png, min_long_side=190)[0].shape == (600, 800, 3)  # only JPEG has DCT scaling


def test_a_file_decoded_at_reduced_size_gives_the_same_fix_in_full_size_pixels(
    aliked_localizer: Localizer, raster: Raster, tmp_path
):
    from datetime import datetime, timezone

    from wildnav.exif_writer import DroneTags, write_drone_jpeg

    cam = CameraModel.from_diagonal_fov(2560, 1920, 80.0)
    e, n = raster.xy(0.3, 0.5)
    pose = CameraPose(e, n, 100.0, 40.0, -90.0, 0.0)
    img = render_view(raster, cam, pose)
    f35 = round(cam.fx / np.hypot(cam.width, cam.height) * np.hypot(36, 24))
    tags = DroneTags("DJI", "ZH20T", f35 / 5.0, f35, datetime(2026, 6, 1, tzinfo=timezone.utc), 40.0, -90.0, 0.0,
                     40.0, 0.0, 0.0, 100.0, 150.0)
    path = write_drone_jpeg(tmp_path / "big.jpg", img, tags)
    assert aliked_localizer.decode_long_side < 1280  # so this photo is decoded at 1/2 or less
    r = localize_file(aliked_localizer, path)
    lon, lat = truth_lonlat(raster, pose)
    assert r.status == "fix", r
    assert distance_m(r.longitude, r.latitude, lon, lat) <= 2 * GSD
    pts = r.detail.photo_points  # full-size photo pixels
    assert pts[:, 0].max() > 1280 and pts[:, 1].max() > 960


def test_track_prediction_stops_verification_after_one_tile(aliked_localizer: Localizer, raster: Raster):
    e, n = raster.xy(0.33, 0.5)
    pose = CameraPose(e, n, 100.0, 20.0, -90.0, 0.0)
    img = render_view(raster, CAM, pose)
    lon, lat = truth_lonlat(raster, pose)
    free = aliked_localizer.localize(img, _meta(pose), Prior(lat, lon, 150.0))
    assert free.status == "fix"
    # a prediction 5 m from the truth, 3 m sigma: the fix lands inside the gate and nothing else is verified
    plon, plat, _ = GEOD.fwd(lon, lat, 60.0, 5.0)
    gated = aliked_localizer.localize(img, _meta(pose), Prior(lat, lon, 150.0, predicted=(plat, plon, 3.0)))
    assert gated.status == "fix" and gated.extra["verified_tiles"] == 1
    assert distance_m(gated.longitude, gated.latitude, lon, lat) <= 2 * GSD
    # a prediction 200 m away says nothing about this fix: the normal rules apply
    flon, flat, _ = GEOD.fwd(lon, lat, 60.0, 200.0)
    far = aliked_localizer.localize(img, _meta(pose), Prior(lat, lon, 150.0, predicted=(flat, flon, 3.0)))
    assert far.extra["verified_tiles"] == free.extra["verified_tiles"]


def test_tracker_predicts_along_the_velocity():
    track = Track()
    lat0, lon0 = 60.4, 22.3
    for i in range(4):  # 10 m/s due east, one fix every 2 s
        lon, lat, _ = GEOD.fwd(lon0, lat0, 90.0, 20.0 * i)
        track.update(lat, lon, 2.0 * i, 0.5)
    lat_p, lon_p, sigma = track.predicted_lonlat(8.0)
    lon_t, lat_t, _ = GEOD.fwd(lon0, lat0, 90.0, 80.0)
    assert distance_m(lon_p, lat_p, lon_t, lat_t) < 1.0
    assert track.sigma_floor_m <= sigma < 10.0
    assert Track().predicted_lonlat(0.0) is None  # nothing predicted before the first fixes


def test_prior_disc_carries_the_track_prediction():
    from wildnav.localize import LocalizationResult

    tracker = FlightTracker(0.3)
    for i in range(3):
        lon, lat, _ = GEOD.fwd(22.3, 60.4, 0.0, 24.0 * i)
        r = LocalizationResult(f"p{i}.jpg", "fix", latitude=lat, longitude=lon)
        tracker.process(r, 2.0 * i)
    p = prior_disc(tracker, 6.0)
    assert p is not None and p.predicted is not None
    lon_t, lat_t, _ = GEOD.fwd(22.3, 60.4, 0.0, 72.0)
    assert distance_m(p.predicted[1], p.predicted[0], lon_t, lat_t) < 2.0


def test_fast_verification_agrees_with_the_full_matcher(aliked_localizer: Localizer, raster: Raster):

    e, n = raster.xy(0.4, 0.45)
    pose = CameraPose(e, n, 105.0, 130.0, -87.0, 2.0)
    img = render_view(raster, CAM, pose, brightness=1.1, gamma=0.9, noise=0.01)
    lon, lat = truth_lonlat(raster, pose)
    base = aliked_localizer.config
    try:
        fast = aliked_localizer.localize(img, _meta(pose))
        aliked_localizer.config = base.updated(fast_min_inliers=10**6)  # the fast path can never pass
        full = aliked_localizer.localize(img, _meta(pose))
    finally:
        aliked_localizer.config = base
    assert fast.status == full.status == "fix"
    assert fast.extra["full_matcher_tiles"] < fast.extra["verified_tiles"]  # at least one tile without LightGlue
    assert full.extra["full_matcher_tiles"] == full.extra["verified_tiles"]
    for r in (fast, full):
        assert distance_m(r.longitude, r.latitude, lon, lat) <= 2 * GSD
        assert r.confidence >= 0.5
    assert distance_m(fast.longitude, fast.latitude, full.longitude, full.latitude) <= GSD


# (x, y, altitude, heading, pitch, roll, blur, noise, contrast): attitude recorded exactly. In the first case
# the homography pose alone put the fix 3.8 m off (7.5 GSD): its own noise, which the half-sampling test sees
RECORDED_CASES = [
    (0.143, 0.316, 106.1, 209.6, -98.1, -0.8, 1.0, 0.01, 0.70),
    (0.35, 0.55, 95.0, 75.0, -84.0, 3.0, 0.8, 0.02, 1.0),
    (0.45, 0.40, 80.0, 300.0, -93.0, -5.0, 0.0, 0.0, 1.0),
]


@pytest.mark.parametrize("case", RECORDED_CASES, ids=["noisy-pose", "tilted", "tilted-sharp"])
def test_recorded_attitude_is_kept_when_the_pose_only_adds_noise(aliked_localizer: Localizer, raster: Raster, case):

    fx, fy, alt, heading, pitch, roll, blur, noise, contrast = case
    e, n = raster.xy(fx, fy)
    pose = CameraPose(e, n, alt, heading, pitch, roll)
    img = render_view(raster, CAM, pose, blur=blur, noise=noise, contrast=contrast)
    lon, lat = truth_lonlat(raster, pose)
    base = aliked_localizer.config
    try:
        default = aliked_localizer.localize(img, _meta(pose))
        aliked_localizer.config = base.updated(pose_from_homography=False)
        recorded = aliked_localizer.localize(img, _meta(pose))
    finally:
        aliked_localizer.config = base
    assert default.status == recorded.status == "fix"
    err_default = distance_m(default.longitude, default.latitude, lon, lat)
    err_recorded = distance_m(recorded.longitude, recorded.latitude, lon, lat)
    assert err_default <= 2 * GSD
    assert err_default <= err_recorded + 0.5 * GSD  # the pose is used only where it is significant
    sigma = result_sigma_m(default, GSD)
    assert sigma is not None and err_default <= 3 * sigma + GSD
