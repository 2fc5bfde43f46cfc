"""Write drone photos as DJI writes them: JPEG + EXIF (camera, focal lengths, time, optional GPS) + drone-dji XMP.

The XMP packet follows DJI's layout: one ``rdf:Description rdf:about="DJI Meta Data"`` whose attributes
carry ``drone-dji:GimbalYawDegree="+12.30"``-style signed values with two decimals, in the namespace
``http://www.dji.com/drone-dji/1.0/``, stored in an APP1 segment ``http://ns.adobe.com/xap/1.0/\\0``.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from wildnav.atomic import write_bytes_atomic

DJI_NS = "http://www.dji.com/drone-dji/1.0/"

# EXIF tag numbers (TIFF/EXIF 2.32)
TAG_MAKE, TAG_MODEL, TAG_SOFTWARE, TAG_DATETIME = 0x010F, 0x0110, 0x0131, 0x0132
TAG_ORIENTATION = 0x0112
IFD_EXIF, IFD_GPS = 0x8769, 0x8825
TAG_DATETIME_ORIGINAL, TAG_DATETIME_DIGITIZED = 0x9003, 0x9004
TAG_FOCAL_LENGTH, TAG_FOCAL_35MM = 0x920A, 0xA405
TAG_PIXEL_X, TAG_PIXEL_Y = 0xA002, 0xA003
GPS_VERSION, GPS_LAT_REF, GPS_LAT, GPS_LON_REF, GPS_LON, GPS_ALT_REF, GPS_ALT = 0, 1, 2, 3, 4, 5, 6


@dataclass(frozen=True)
class DroneTags:
    """What a DJI drone records with each photo."""

    make: str
    model: str
    focal_length_mm: float
    focal_35mm: int
    taken: datetime
    gimbal_yaw_deg: float
    gimbal_pitch_deg: float
    gimbal_roll_deg: float
    flight_yaw_deg: float
    flight_pitch_deg: float
    flight_roll_deg: float
    relative_altitude_m: float
    absolute_altitude_m: float
    latitude: float | None = None  # written (EXIF GPS + XMP GpsLatitude) only when given
    longitude: float | None = None
    software: str = "wildnav-simulate"


def _signed(v: float) -> str:
    """DJI's number format: explicit sign, two decimals (``+12.30``, ``-90.00``)."""
    return f"{v:+.2f}"


def wrap_deg(v: float) -> float:
    """An angle in (-180, 180], as DJI writes yaw."""
    w = math.fmod(v + 180.0, 360.0)
    if w < 0:
        w += 360.0
    w -= 180.0
    return 180.0 if w == -180.0 else w


def dji_xmp(tags: DroneTags) -> bytes:
    """The XMP packet a DJI drone writes (attribute form)."""
    date = tags.taken.strftime("%Y-%m-%d")
    attrs = [
        ("xmp:ModifyDate", date),
        ("xmp:CreateDate", date),
        ("tiff:Make", tags.make),
        ("tiff:Model", tags.model),
        ("dc:format", "image/jpeg"),
    ]
    if tags.latitude is not None and tags.longitude is not None:
        attrs += [("drone-dji:GpsLatitude", f"{tags.latitude:+.8f}"),
                  ("drone-dji:GpsLongtitude", f"{tags.longitude:+.8f}")]  # sic: DJI's spelling
    attrs += [
        ("drone-dji:AbsoluteAltitude", _signed(tags.absolute_altitude_m)),
        ("drone-dji:RelativeAltitude", _signed(tags.relative_altitude_m)),
        ("drone-dji:GimbalRollDegree", _signed(tags.gimbal_roll_deg)),
        ("drone-dji:GimbalYawDegree", _signed(wrap_deg(tags.gimbal_yaw_deg))),
        ("drone-dji:GimbalPitchDegree", _signed(tags.gimbal_pitch_deg)),
        ("drone-dji:FlightRollDegree", _signed(tags.flight_roll_deg)),
        ("drone-dji:FlightYawDegree", _signed(wrap_deg(tags.flight_yaw_deg))),
        ("drone-dji:FlightPitchDegree", _signed(tags.flight_pitch_deg)),
        ("drone-dji:CamReverse", "0"),
        ("drone-dji:GimbalReverse", "0"),
        ("drone-dji:RtkFlag", "0"),
        ("crs:Version", "7.0"),
        ("crs:HasSettings", "False"),
        ("crs:HasCrop", "False"),
        ("crs:AlreadyApplied", "False"),
    ]
    body = "\n".join(f'   {k}="{v}"' for k, v in attrs)
    text = (
        '<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?>\n'
        '<x:xmpmeta xmlns:x="adobe:ns:meta/">\n'
        ' <rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">\n'
        '  <rdf:Description rdf:about="DJI Meta Data"\n'
        '    xmlns:tiff="http://ns.adobe.com/tiff/1.0/"\n'
        '    xmlns:exif="http://ns.adobe.com/exif/1.0/"\n'
        '    xmlns:xmp="http://ns.adobe.com/xap/1.0/"\n'
        '    xmlns:xmpMM="http://ns.adobe.com/xap/1.0/mm/"\n'
        '    xmlns:dc="http://purl.org/dc/elements/1.1/"\n'
        '    xmlns:crs="http://ns.adobe.com/camera-raw-settings/1.0/"\n'
        f'    xmlns:drone-dji="{DJI_NS}"\n'
        f"{body}>\n"
        "  </rdf:Description>\n"
        " </rdf:RDF>\n"
        "</x:xmpmeta>\n"
        '<?xpacket end="w"?>'
    )
    return text.encode("utf-8")


def _dms(value: float) -> tuple[IFDRational, IFDRational, IFDRational]:
    v = abs(value)
    d = int(v)
    mnt = int((v - d) * 60)
    s = (v - d - mnt / 60) * 3600
    return IFDRational(d, 1), IFDRational(mnt, 1), IFDRational(round(s * 10000), 10000)


def exif_bytes(tags: DroneTags, width: int, height: int) -> bytes:
    """EXIF block (TIFF header + IFD0/ExifIFD/GPS IFD) as Pillow serialises it."""
    exif = Image.Exif()
    stamp = tags.taken.strftime("%Y:%m:%d %H:%M:%S")
    exif[TAG_MAKE] = tags.make
    exif[TAG_MODEL] = tags.model
    exif[TAG_SOFTWARE] = tags.software
    exif[TAG_DATETIME] = stamp
    exif[TAG_ORIENTATION] = 1
    sub = exif.get_ifd(IFD_EXIF)
    sub[TAG_DATETIME_ORIGINAL] = stamp
    sub[TAG_DATETIME_DIGITIZED] = stamp
    sub[TAG_FOCAL_LENGTH] = IFDRational(round(tags.focal_length_mm * 100), 100)
    sub[TAG_FOCAL_35MM] = int(tags.focal_35mm)
    sub[TAG_PIXEL_X] = int(width)
    sub[TAG_PIXEL_Y] = int(height)
    if tags.latitude is not None and tags.longitude is not None:
        gps = exif.get_ifd(IFD_GPS)
        gps[GPS_VERSION] = b"\x02\x03\x00\x00"
        gps[GPS_LAT_REF] = "N" if tags.latitude >= 0 else "S"
        gps[GPS_LAT] = _dms(tags.latitude)
        gps[GPS_LON_REF] = "E" if tags.longitude >= 0 else "W"
        gps[GPS_LON] = _dms(tags.longitude)
        gps[GPS_ALT_REF] = 0 if tags.absolute_altitude_m >= 0 else 1
        gps[GPS_ALT] = IFDRational(round(abs(tags.absolute_altitude_m) * 1000), 1000)
    return exif.tobytes()


def encode_drone_jpeg(image: np.ndarray, tags: DroneTags, quality: int = 92) -> bytes:
    """JPEG bytes of an RGB uint8 image with DJI EXIF and XMP (deterministic for the same input)."""
    h, w = image.shape[:2]
    buf = io.BytesIO()
    Image.fromarray(image, "RGB").save(
        buf, "JPEG", quality=int(quality), subsampling="4:2:0", exif=exif_bytes(tags, w, h), xmp=dji_xmp(tags)
    )
    return buf.getvalue()


def write_drone_jpeg(path: str | Path, image: np.ndarray, tags: DroneTags, quality: int = 92) -> Path:
    """Write :func:`encode_drone_jpeg` output atomically to ``path``."""
    write_bytes_atomic(path, encode_drone_jpeg(image, tags, quality))
    return Path(path)
