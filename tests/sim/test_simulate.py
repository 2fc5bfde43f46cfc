"""The simulator: rendering geometry against wildnav.camera both ways, determinism, metadata round trip."""

from __future__ import annotations

import csv
import hashlib
import json

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from wildnav.camera import camera_preset, ground_to_image, image_to_ground
from wildnav.cli import app
from wildnav.errors import InvalidInputError
from wildnav.geo import WGS84, transformer
from wildnav.simulate import TRUTH_COLUMNS, GeoSource, ViewPose, local_crs, render_view, simulate_flight

MARKER_CRS = "EPSG:3067"  # as in conftest.marker_raster

CAM = camera_preset("h20t", width=320)
VIEWS = [
    ViewPose(22.3, 60.4, 25.0, 0.0),
    ViewPose(22.30004, 60.40002, 22.0, 37.0, -86.0, 2.5),
    ViewPose(22.29997, 60.39999, 27.0, 250.0, -93.0, -3.0),
    ViewPose(22.3, 60.40001, 40.0, 123.0, -88.0, 1.0),  # decimated read (photo GSD 2x the raster's)
]


def _blob_centroid(red: np.ndarray, u: float, v: float, r: int = 7) -> tuple[float, float]:
    i0, j0 = int(u), int(v)
    win = np.clip(red[j0 - r:j0 + r + 1, i0 - r:i0 + r + 1].astype(float) - 30, 0, None)
    gy, gx = np.mgrid[j0 - r:j0 + r + 1, i0 - r:i0 + r + 1] + 0.5
    return float((win * gx).sum() / win.sum()), float((win * gy).sum() / win.sum())


@pytest.mark.parametrize("view", VIEWS)
def test_rendered_ground_points_land_where_wildnav_projects_them(marker_raster, view):
    """A ground point rendered into a photo and located back lands within 0.5 px, in both directions."""
    path, blobs = marker_raster
    with GeoSource(path) as src:
        rendered = render_view(src, CAM, view)
    assert rendered.fit_residual_px < 0.01
    frame = local_crs(view.lon, view.lat)
    lon, lat = transformer(MARKER_CRS, WGS84).transform(blobs[:, 0], blobs[:, 1])
    e, n = transformer(WGS84, frame).transform(lon, lat)
    uv = ground_to_image(CAM, view.camera_pose(), np.asarray(e), np.asarray(n))
    inside = (uv[:, 0] > 12) & (uv[:, 0] < CAM.width - 12) & (uv[:, 1] > 12) & (uv[:, 1] < CAM.height - 12)
    assert inside.sum() >= 3
    red = rendered.image[..., 0]
    for (u, v), (bx, by) in zip(uv[inside], blobs[inside], strict=True):
        cu, cv = _blob_centroid(red, u, v)
        assert np.hypot(cu - u, cv - v) < 0.5  # world -> photo
        g = image_to_ground(CAM, view.camera_pose(), np.array([cu]), np.array([cv]))  # photo -> world
        glon, glat = transformer(frame, WGS84).transform(g[:, 0], g[:, 1])
        gx, gy = transformer(WGS84, MARKER_CRS).transform(glon, glat)
        err_px = np.hypot(gx[0] - bx, gy[0] - by) / rendered.gsd_m
        assert err_px < 0.5


def test_same_seed_gives_same_bytes(tiny_world, tmp_path):
    kw = {"count": 2, "altitude_m": 40.0, "width": 256, "photometric": "strong", "seed": 4, "heading_bias_deg": 3.0}
    a = simulate_flight(tiny_world, tmp_path / "a", **kw)
    b = simulate_flight(tiny_world, tmp_path / "b", **kw)
    c = simulate_flight(tiny_world, tmp_path / "c", **{**kw, "seed": 5})
    digest = lambda p: hashlib.sha256(p.read_bytes()).hexdigest()  # noqa: E731
    assert [digest(p.path) for p in a] == [digest(p.path) for p in b]
    assert digest(tmp_path / "a" / "truth.csv") == digest(tmp_path / "b" / "truth.csv")
    assert [digest(p.path) for p in a] != [digest(p.path) for p in c]


def test_metadata_round_trip_through_wildnav_reader(tiny_world, tmp_path):
    photos = simulate_flight(tiny_world, tmp_path, count=3, altitude_m=40.0, width=256, heading_bias_deg=10.0,
                             heading_noise_deg=1.0, gps=True, seed=2)
    raw = photos[0].path.read_bytes()
    assert b"http://ns.adobe.com/xap/1.0/\x00" in raw and b'xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"' in raw
    assert b'drone-dji:GimbalPitchDegree="-90.00"' in raw and b'drone-dji:RelativeAltitude="+40.00"' in raw
    from wildnav.metadata import read_photo_metadata

    for p in photos:
        md = read_photo_metadata(p.path)
        assert (md.width, md.height) == (256, 192)
        assert md.make == "DJI" and md.model == "ZH20T"
        assert md.focal_35mm == 24 and md.focal_length_mm == pytest.approx(4.5)
        assert md.datetime_original is not None
        assert (md.gimbal_yaw_deg - p.recorded_heading_deg + 180) % 360 - 180 == pytest.approx(0, abs=0.006)
        assert md.gimbal_pitch_deg == -90.0 and md.gimbal_roll_deg == 0.0
        assert md.relative_altitude_m == pytest.approx(40.0)
        assert md.gps_latitude == pytest.approx(p.latitude, abs=1e-6)
        assert md.gps_longitude == pytest.approx(p.longitude, abs=1e-6)
        assert md.xmp_latitude == pytest.approx(p.latitude, abs=1e-7)
        assert md.xmp_longitude == pytest.approx(p.longitude, abs=1e-7)
        assert (md.heading_deg - p.recorded_heading_deg + 180) % 360 - 180 == pytest.approx(0, abs=0.006)
        # the heading bias is in the recorded yaw, not in the truth
        assert ((p.recorded_heading_deg - p.heading_deg + 180) % 360 - 180) == pytest.approx(10.0, abs=4.0)
    with Image.open(photos[0].path) as im:  # an independent reader agrees
        desc = im.getxmp()["xmpmeta"]["RDF"]["Description"]
        assert desc["GimbalYawDegree"].startswith(("+", "-"))
    with open(tmp_path / "truth.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == TRUTH_COLUMNS and len(rows) == 3


def test_paths_and_errors(tiny_world, tmp_path):
    with GeoSource(tiny_world) as src:
        c = src.center_lonlat
    line = {"type": "Feature", "properties": {},
            "geometry": {"type": "LineString", "coordinates": [[c[0] - 0.0003, c[1]], [c[0] + 0.0003, c[1]]]}}
    gj = tmp_path / "line.geojson"
    gj.write_text(json.dumps(line))
    photos = simulate_flight(tiny_world, tmp_path / "gj", path=str(gj), count=3, altitude_m=30, width=160,
                             photometric="none")
    assert [round(p.heading_deg) for p in photos] == [90, 90, 90]
    assert photos[0].longitude == pytest.approx(c[0] - 0.0003, abs=1e-7)
    rnd = simulate_flight(tiny_world, tmp_path / "rnd", path="random", count=3, altitude_m=30, width=160)
    assert all(p.valid_fraction == 1.0 for p in rnd)
    with pytest.raises(InvalidInputError, match="lower --altitude"):
        simulate_flight(tiny_world, tmp_path / "high", altitude_m=500, count=1)
    with pytest.raises(InvalidInputError):
        simulate_flight(tiny_world, tmp_path / "bad", photometric="extreme")


def test_cli_simulate(tiny_world, tmp_path):
    r = CliRunner().invoke(app, ["simulate", "--raster", str(tiny_world), "--out", str(tmp_path / "f"), "--count", "2",
                                 "--altitude", "35", "--width", "200", "--photometric", "strong"])
    assert r.exit_code == 0, r.output
    assert len(list((tmp_path / "f").glob("DJI_*.JPG"))) == 2
    r = CliRunner().invoke(app, ["simulate", "--out", str(tmp_path / "g")])
    assert r.exit_code == 1 and "error:" in r.output
    r = CliRunner().invoke(app, ["simulate", "--raster", str(tmp_path / "nope.tif"), "--out", str(tmp_path / "g")])
    assert r.exit_code == 1 and "does not exist" in r.output


def test_waypoint_altitude_overrides_the_flight_altitude(tiny_world, tmp_path):
    from wildnav.metadata import read_photo_metadata
    from wildnav.simulate import Waypoint

    base = simulate_flight(tiny_world, tmp_path / "a", count=2, altitude_m=40.0, width=256, seed=2)
    wps = [Waypoint(p.longitude, p.latitude, p.heading_deg, alt) for p, alt in zip(base, (30.0, None), strict=True)]
    photos = simulate_flight(tiny_world, tmp_path / "b", waypoints=wps, altitude_m=40.0, width=256, seed=2)
    assert [p.altitude_m for p in photos] == [30.0, 40.0]
    assert read_photo_metadata(photos[0].path).relative_altitude_m == pytest.approx(30.0)
    assert photos[0].gsd_m == pytest.approx(0.75 * base[0].gsd_m, rel=0.02)  # ground metres per px scale with height
    assert photos[1].gsd_m == pytest.approx(base[1].gsd_m, rel=1e-6)
    assert photos[1].path.read_bytes() == base[1].path.read_bytes()
