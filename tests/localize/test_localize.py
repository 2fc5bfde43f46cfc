"""End to end: rendered views with a known pose are localized within 2 GSD-metres, or honestly not at all."""

from __future__ import annotations

import numpy as np
import pytest

from tests.localize.localize_synth import GSD, Raster, map_bbox, render_view, truth_lonlat
from wildnav.camera import CameraModel, CameraPose
from wildnav.geo import GEOD, distance_m, to_lonlat
from wildnav.localize import Localizer, Prior, make_view, single_localizer
from wildnav.metadata import PhotoMetadata

CAM = CameraModel.from_diagonal_fov(640, 480, 80.0)
F35 = CAM.fx / np.hypot(CAM.width, CAM.height) * np.hypot(36, 24)


def meta_for(pose: CameraPose, *, heading: bool = True, altitude: bool = True) -> PhotoMetadata:
    return PhotoMetadata(
        "view.jpg",
        CAM.width,
        CAM.height,
        focal_35mm=F35,
        relative_altitude_m=pose.altitude_m if altitude else None,
        gimbal_yaw_deg=pose.heading_deg if heading else None,
        gimbal_pitch_deg=pose.pitch_deg,
        gimbal_roll_deg=pose.roll_deg,
    )


def grid_convergence(raster: Raster, pose: CameraPose) -> float:
    """True-north azimuth of the raster CRS's grid north at the pose (degrees)."""
    lon0, lat0 = to_lonlat(raster.crs, pose.east, pose.north)
    lon1, lat1 = to_lonlat(raster.crs, pose.east, pose.north + 20.0)
    return float(GEOD.inv(float(lon0), float(lat0), float(lon1), float(lat1))[0])


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def pose_at(raster: Raster, fx: float, fy: float, alt: float, heading: float, pitch=-90.0, roll=0.0) -> CameraPose:
    e, n = raster.xy(fx, fy)
    return CameraPose(e, n, alt, heading, pitch, roll)


CASES = [
    # (x, y fraction of the world, altitude, heading, pitch, roll, photometric)
    (0.20, 0.35, 95.0, 0.0, -90.0, 0.0, {}),
    (0.33, 0.60, 80.0, 137.0, -84.0, 3.0, {"brightness": 1.2, "gamma": 0.8}),
    (0.42, 0.45, 115.0, 251.0, -93.0, -4.0, {"contrast": 0.8, "blur": 0.8, "noise": 0.02}),
]


@pytest.mark.parametrize("case", CASES, ids=["nadir", "tilted-bright", "tilted-blur-noise"])
def test_aliked_fix_within_two_gsd(aliked_localizer: Localizer, raster: Raster, case):
    fx, fy, alt, heading, pitch, roll, photo = case
    pose = pose_at(raster, fx, fy, alt, heading, pitch, roll)
    img = render_view(raster, CAM, pose, **photo)
    r = aliked_localizer.localize(img, meta_for(pose))
    lon, lat = truth_lonlat(raster, pose)
    assert r.status == "fix", r
    assert distance_m(r.longitude, r.latitude, lon, lat) <= 2 * GSD
    assert r.confidence >= 0.5
    assert angle_diff(r.heading_deg, heading + grid_convergence(raster, pose)) < 1.5
    assert r.detail is not None and len(r.detail.photo_points) == r.inliers


def test_sift_many_views_within_two_gsd(sift_localizer: Localizer, raster: Raster):
    rng = np.random.default_rng(11)
    errors = []
    for _ in range(5):
        pose = pose_at(
            raster,
            rng.uniform(0.15, 0.45),
            rng.uniform(0.3, 0.7),
            rng.uniform(80, 120),
            rng.uniform(0, 360),
            -90 + rng.uniform(-7, 7),
            rng.uniform(-4, 4),
        )
        img = render_view(raster, CAM, pose, brightness=rng.uniform(0.8, 1.2), gamma=rng.uniform(0.8, 1.2))
        r = sift_localizer.localize(img, meta_for(pose))
        lon, lat = truth_lonlat(raster, pose)
        assert r.is_fix, r
        errors.append(distance_m(r.longitude, r.latitude, lon, lat))
    assert max(errors) <= 2 * GSD, errors


def test_unknown_heading_is_searched_and_reported(aliked_localizer: Localizer, aliked_map, raster: Raster):
    # a 90 degree search step keeps the test short (the default is 45); the caches are shared, not reloaded
    loc = single_localizer(aliked_map, "aliked", tile_features=aliked_localizer.tile_features, rotation_step_deg=90.0)
    pose = pose_at(raster, 0.28, 0.5, 100.0, 187.0)
    img = render_view(raster, CAM, pose)
    r = loc.localize(img, meta_for(pose, heading=False))
    lon, lat = truth_lonlat(raster, pose)
    assert r.is_fix, r
    assert distance_m(r.longitude, r.latitude, lon, lat) <= 2 * GSD
    assert angle_diff(r.heading_deg, 187.0 + grid_convergence(raster, pose)) < 2.0


def test_unknown_altitude_uses_a_scale_search(sift_localizer: Localizer, raster: Raster):
    pose = pose_at(raster, 0.3, 0.4, 100.0, 30.0)
    r = sift_localizer.localize(render_view(raster, CAM, pose), meta_for(pose, altitude=False))
    lon, lat = truth_lonlat(raster, pose)
    assert r.is_fix, r
    assert distance_m(r.longitude, r.latitude, lon, lat) <= 2 * GSD


@pytest.mark.parametrize("fx", [0.8, 0.9])
def test_view_outside_the_map_is_no_fix(aliked_localizer: Localizer, raster: Raster, fx: float):
    pose = pose_at(raster, fx, 0.5, 90.0, 45.0)
    r = aliked_localizer.localize(render_view(raster, CAM, pose), meta_for(pose))
    assert r.status.startswith("no_fix:"), r
    assert r.latitude is None and r.longitude is None


@pytest.mark.parametrize("kind", ["uniform", "water"])
def test_featureless_view_is_no_fix(aliked_localizer: Localizer, kind: str):
    if kind == "uniform":
        img = np.full((480, 640, 3), 128, np.uint8)
    else:
        yy, xx = np.mgrid[0:480, 0:640]
        base = np.stack([20 + 0.02 * xx, 60 + 0.01 * yy, 110 + 0.03 * xx], axis=-1)
        img = np.clip(base + np.random.default_rng(0).normal(0, 1.0, base.shape), 0, 255).astype(np.uint8)
    pose = CameraPose(0, 0, 100.0, 10.0)
    r = aliked_localizer.localize(img, meta_for(pose))
    assert r.status.startswith("no_fix:"), r
    assert r.latitude is None


def test_prior_restricts_the_candidates(sift_localizer: Localizer, raster: Raster):
    pose = pose_at(raster, 0.25, 0.5, 100.0, 0.0)
    lon, lat = truth_lonlat(raster, pose)
    near = sift_localizer.candidate_tiles(Prior(lat, lon, 60.0))
    assert 0 < len(near) < len(sift_localizer.tiles)
    r = sift_localizer.localize(render_view(raster, CAM, pose), meta_for(pose), Prior(lat, lon, 60.0))
    assert r.is_fix and r.tile in near
    far = sift_localizer.localize(render_view(raster, CAM, pose), meta_for(pose), Prior(lat + 0.5, lon, 100.0))
    assert far.status == "no_fix:outside_map"


def test_prior_parse():
    p = Prior.parse("60.1,22.3,250")
    assert (p.latitude, p.longitude, p.radius_m) == (60.1, 22.3, 250.0)
    with pytest.raises(ValueError):
        Prior.parse("60.1,22.3")
    with pytest.raises(ValueError):
        Prior.parse("95,22.3,10")


def test_make_view_rotates_clockwise_and_scales():
    img = np.zeros((100, 200, 3), np.uint8)
    v = make_view(img, 90.0, 0.5)
    assert v.image.shape[:2] == (100, 50)  # 200x100 scaled to 100x50, then turned a quarter
    top_mid = np.array([100.0, 0.0, 1.0])  # top edge of the original goes to the right edge
    x, y, _ = v.affine @ top_mid
    assert x == pytest.approx(50.0, abs=1.0) and y == pytest.approx(50.0, abs=1.0)
    assert v.original_size == (200, 100)


def test_unreadable_input_is_no_fix(sift_localizer: Localizer, tmp_path):
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"\xff\xd8\xff\xe0 truncated")
    r = sift_localizer.localize(bad)
    assert r.status == "no_fix:unreadable_image" and "broken.jpg" in r.message


@pytest.mark.shared_data
def test_real_orthophoto_in_a_national_grid(shared_rasters, tmp_path_factory):
    """A real orthophoto in the Dutch grid (EPSG:28992), mapped by tilegen into UTM; views from the source."""
    src = next((p for p in shared_rasters if p.name == "test_tiled.tif"), None)
    if src is None:
        pytest.skip("test_tiled.tif absent")
    from tilegen.build import build_map

    raster = Raster.open(src)
    out = tmp_path_factory.mktemp("real") / "map"
    bbox = map_bbox(raster, fraction=0.995)
    report = build_map([str(src)], out, bbox=bbox, gsd=0.5, tile_size=(320, 256), features="sift")
    assert report.complete
    loc = single_localizer(out, "sift")
    assert loc.manifest.crs != raster.crs  # reprojected by tilegen
    cam = CameraModel.from_diagonal_fov(480, 360, 80.0)
    rng = np.random.default_rng(4)
    for _ in range(2):
        pose = pose_at(raster, rng.uniform(0.35, 0.65), rng.uniform(0.35, 0.65), 70.0, rng.uniform(0, 360))
        img = render_view(raster, cam, pose, gamma=0.9)
        meta = PhotoMetadata(
            "real.jpg",
            480,
            360,
            focal_35mm=cam.fx / np.hypot(480, 360) * np.hypot(36, 24),
            relative_altitude_m=70.0,
            gimbal_yaw_deg=pose.heading_deg,
        )
        r = loc.localize(img, meta)
        tlon, tlat = truth_lonlat(raster, pose)
        assert r.is_fix, r
        assert distance_m(r.longitude, r.latitude, tlon, tlat) <= 2 * 0.5


def test_baseline_reextracts_every_tile_and_agrees(sift_localizer: Localizer, raster: Raster):
    from wildnav.baseline import BaselineLocalizer

    pose = pose_at(raster, 0.3, 0.45, 100.0, 60.0)
    img = render_view(raster, CAM, pose)
    base = BaselineLocalizer(sift_localizer).localize(img, meta_for(pose))
    ours = sift_localizer.localize(img, meta_for(pose))
    lon, lat = truth_lonlat(raster, pose)
    assert base.is_fix and ours.is_fix
    assert base.extra["tiles_processed"] == len(sift_localizer.tiles)
    assert distance_m(base.longitude, base.latitude, lon, lat) <= 2 * GSD


def test_unrecorded_tilt_is_recovered_from_the_homography(aliked_localizer: Localizer, raster: Raster, monkeypatch):
    """The photo says nadir but the camera was tilted 6 deg: the fix must still be within 2 GSD-metres."""
    import dataclasses

    pose = pose_at(raster, 0.30, 0.50, 110.0, 64.0, pitch=-84.0, roll=2.5)
    img = render_view(raster, CAM, pose)
    recorded = dataclasses.replace(pose, pitch_deg=-90.0, roll_deg=0.0)
    lon, lat = truth_lonlat(raster, pose)
    r = aliked_localizer.localize(img, meta_for(recorded))
    assert r.status == "fix", r
    assert distance_m(r.longitude, r.latitude, lon, lat) <= 2 * GSD
    # the recorded-attitude fallback is what the pose replaces: ~ altitude x tan(tilt) off
    monkeypatch.setattr(
        aliked_localizer, "config", aliked_localizer.config.updated(pose_from_homography=False)
    )
    r0 = aliked_localizer.localize(img, meta_for(recorded))
    assert distance_m(r0.longitude, r0.latitude, lon, lat) > 5.0
