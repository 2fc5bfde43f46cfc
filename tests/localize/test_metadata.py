"""Photo metadata: DJI and senseFly XMP, EXIF GPS/focal/size/time, heading rules, capture-time order."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from wildnav.errors import ImageReadError
from wildnav.metadata import parse_exif_datetime, parse_xmp, read_photo_metadata
from wildnav.photos import find_photos, load_photo, order_by_capture_time

DJI_XMP = """<?xpacket begin='\ufeff' id='W5M0MpCehiHzreSzNTczkc9d'?>
<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">
<rdf:Description rdf:about="" xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"
  drone-dji:AbsoluteAltitude="+154.20" drone-dji:RelativeAltitude="+119.98"
  drone-dji:GpsLatitude="60.403241" drone-dji:GpsLongtitude="22.462133"
  drone-dji:GimbalRollDegree="+0.00" drone-dji:GimbalYawDegree="-4.70" drone-dji:GimbalPitchDegree="-89.30"
  drone-dji:FlightRollDegree="-8.50" drone-dji:FlightYawDegree="+1.60" drone-dji:FlightPitchDegree="-11.00"/>
</rdf:RDF></x:xmpmeta><?xpacket end='w'?>"""

SENSEFLY_XMP = """<?xpacket begin='\ufeff' id='W5M0MpCehiHzreSzNTczkc9d'?>
<x:xmpmeta xmlns:x='adobe:ns:meta/'><rdf:RDF xmlns:rdf='http://www.w3.org/1999/02/22-rdf-syntax-ns#'>
 <rdf:Description rdf:about='' xmlns:sensefly='http://ns.sensefly.com/sensefly/1.0/'>
  <sensefly:Heading>70.5</sensefly:Heading><sensefly:Height>66.1</sensefly:Height>
  <sensefly:PitchAngle>2.5</sensefly:PitchAngle><sensefly:RollAngle>-2.9</sensefly:RollAngle>
  <sensefly:Latitude>41.0346708</sensefly:Latitude><sensefly:Longitude>-83.3057253</sensefly:Longitude>
 </rdf:Description></rdf:RDF></x:xmpmeta>"""


def _write_jpeg(path: Path, xmp: str | None, *, when: str | None = None, gps: bool = False, f35: int | None = 24):
    img = Image.fromarray(np.full((48, 64, 3), 120, np.uint8))
    exif = Image.Exif()
    exif[271] = "DJI"
    exif[272] = "FC6310"
    sub = exif.get_ifd(0x8769)
    sub[37386] = 8.8
    if f35:
        sub[41989] = f35
    if when:
        sub[36867] = when
    if gps:
        g = exif.get_ifd(0x8825)
        g[1], g[2], g[3], g[4] = "N", (60.0, 24.0, 11.67), "E", (22.0, 27.0, 43.68)
    kwargs = {"exif": exif.tobytes()}
    if xmp:
        kwargs["xmp"] = xmp.encode("utf-8")
    img.save(path, "JPEG", **kwargs)
    return path


def test_dji_xmp_and_exif(tmp_path):
    p = _write_jpeg(tmp_path / "dji.jpg", DJI_XMP, when="2022:05:01 10:00:00", gps=True)
    m = read_photo_metadata(p)
    assert (m.width, m.height) == (64, 48)
    assert m.make == "DJI"
    assert m.gimbal_yaw_deg == pytest.approx(-4.70)
    assert m.gimbal_pitch_deg == pytest.approx(-89.30)
    assert m.flight_yaw_deg == pytest.approx(1.60)
    assert m.flight_roll_deg == pytest.approx(-8.50)
    assert m.relative_altitude_m == pytest.approx(119.98)
    assert m.absolute_altitude_m == pytest.approx(154.20)
    assert m.xmp_latitude == pytest.approx(60.403241)
    assert m.xmp_longitude == pytest.approx(22.462133)  # from GpsLongtitude (sic)
    assert m.gps_latitude == pytest.approx(60 + 24 / 60 + 11.67 / 3600)
    assert m.gps_longitude == pytest.approx(22 + 27 / 60 + 43.68 / 3600)
    assert m.focal_length_mm == pytest.approx(8.8) and m.focal_35mm == 24
    assert m.datetime_original == datetime(2022, 5, 1, 10, 0, 0)
    # heading = gimbal yaw (absolute on DJI), plus the offset, in [0, 360)
    assert m.heading_deg == pytest.approx(355.3)
    assert m.with_heading_offset(15).heading_deg == pytest.approx(10.3)
    assert m.altitude_m == pytest.approx(119.98)
    assert m.camera_pitch_deg == pytest.approx(-89.30)
    cam = m.camera()
    assert cam is not None and cam.width == 64


def test_flight_yaw_when_no_gimbal_yaw():
    xmp = DJI_XMP.replace('drone-dji:GimbalYawDegree="-4.70"', "").encode()
    fields = parse_xmp(xmp)
    assert "gimbal_yaw_deg" not in fields and fields["flight_yaw_deg"] == pytest.approx(1.6)


def test_dji_element_form_and_bad_xmp():
    xmp = (
        b'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
        b'<rdf:Description xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/">'
        b"<drone-dji:GimbalYawDegree>+12.5</drone-dji:GimbalYawDegree></rdf:Description></rdf:RDF></x:xmpmeta>"
    )
    assert parse_xmp(xmp) == {"gimbal_yaw_deg": 12.5}
    assert parse_xmp(b"<not xml") == {}
    # entity expansion is refused by defusedxml, not expanded
    bomb = b'<?xml version="1.0"?><!DOCTYPE x [<!ENTITY a "aaaa">]><x>&a;</x>'
    assert parse_xmp(bomb) == {}


def test_sensefly_xmp(tmp_path):
    p = _write_jpeg(tmp_path / "ebee.jpg", SENSEFLY_XMP, f35=None)
    m = read_photo_metadata(p)
    assert m.sensefly_heading_deg == pytest.approx(70.5)
    assert m.heading_deg == pytest.approx(70.5)
    assert m.altitude_m == pytest.approx(66.1)
    assert m.camera_pitch_deg == pytest.approx(-87.5)
    assert m.camera_roll_deg == pytest.approx(-2.9)
    assert m.latitude == pytest.approx(41.0346708) and m.longitude == pytest.approx(-83.3057253)
    assert m.camera() is None  # focal length without sensor size or 35 mm equivalent


def test_no_metadata_png(tmp_path):
    p = tmp_path / "plain.png"
    Image.fromarray(np.zeros((20, 30, 3), np.uint8)).save(p)
    m = read_photo_metadata(p)
    assert (m.width, m.height) == (30, 20)
    assert m.heading_deg is None and m.altitude_m is None and m.camera() is None


def test_datetime_formats():
    assert parse_exif_datetime("2013:06:04 13:37:29") == datetime(2013, 6, 4, 13, 37, 29)
    assert parse_exif_datetime("2020-06-23 15:17:15") == datetime(2020, 6, 23, 15, 17, 15)
    assert parse_exif_datetime("    ") is None and parse_exif_datetime(None) is None


def test_corrupt_and_truncated_images(tmp_path):
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not an image at all")
    with pytest.raises(ImageReadError):
        read_photo_metadata(bad)
    good = _write_jpeg(tmp_path / "good.jpg", None)
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(good.read_bytes()[:200])
    with pytest.raises(ImageReadError):
        load_photo(cut)


def test_capture_time_order(tmp_path):
    a = _write_jpeg(tmp_path / "a.jpg", None, when="2022:05:01 10:00:09")
    b = _write_jpeg(tmp_path / "b.jpg", None, when="2022:05:01 10:00:01")
    c = _write_jpeg(tmp_path / "c.jpg", None)
    Image.fromarray(np.zeros((20, 30, 3), np.uint8)).save(tmp_path / "0.tif")
    (tmp_path / "notes.txt").write_text("x")
    found = find_photos([tmp_path])
    assert {p.name for p in found} == {"a.jpg", "b.jpg", "c.jpg", "0.tif"}
    assert [p.name for p in order_by_capture_time(found)] == ["b.jpg", "a.jpg", "0.tif", "c.jpg"]
    assert a.exists() and b.exists() and c.exists()


@pytest.mark.shared_data
def test_real_sensefly_photo(shared_data):
    p = shared_data / "photos" / "seneca_IMG_0446.jpg"
    if not p.exists():
        pytest.skip("seneca_IMG_0446.jpg absent")
    m = read_photo_metadata(p)
    assert (m.width, m.height) == (3240, 2430)
    assert m.heading_deg == pytest.approx(70.062, abs=1e-3)
    assert m.altitude_m == pytest.approx(66.111, abs=1e-3)
    assert m.camera_pitch_deg == pytest.approx(-90 + 2.563, abs=1e-3)
    assert m.latitude == pytest.approx(41.0346708, abs=1e-6)
    assert m.longitude == pytest.approx(-83.3057253, abs=1e-6)
    assert m.datetime_original == datetime(2013, 6, 4, 13, 37, 29)
    cam = m.camera()  # 4.3 mm on a ~6.2 mm wide sensor, image stored at 3240 of 4000 px
    assert cam is not None and cam.fx == pytest.approx(2248, rel=0.01)


@pytest.mark.shared_data
def test_real_dji_thermal_photo(shared_data):
    p = shared_data / "photos" / "H20T_DJI_0001_R.JPG"
    if not p.exists():
        pytest.skip("H20T_DJI_0001_R.JPG absent")
    m = read_photo_metadata(p)
    assert (m.width, m.height) == (640, 512)
    assert m.make == "DJI" and m.model == "ZH20T"
    assert m.focal_length_mm == pytest.approx(13.5) and m.focal_35mm == 58
    assert m.datetime_original == datetime(2020, 6, 23, 15, 17, 15)
    assert m.latitude is None and m.heading_deg is None  # no GPS, no drone-dji XMP
    rgb, _ = load_photo(p)  # an MPO: the first frame is read
    assert rgb.shape == (512, 640, 3)
