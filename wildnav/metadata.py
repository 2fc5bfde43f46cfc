"""Photo metadata: EXIF (Pillow) and XMP (parsed as XML with defusedxml) of drone photos.

Read fields
-----------
* EXIF: image size, ``DateTimeOriginal``, ``FocalLength``, ``FocalLengthIn35mmFilm``, the focal-plane
  resolution (sensor size), ``Make``/``Model``, GPS latitude/longitude/altitude.
* DJI XMP (namespace ``http://www.dji.com/drone-dji/1.0/``, attributes or elements): ``GimbalYawDegree``,
  ``GimbalPitchDegree``, ``GimbalRollDegree``, ``FlightYawDegree``, ``FlightPitchDegree``,
  ``FlightRollDegree``, ``RelativeAltitude``, ``AbsoluteAltitude``, ``GpsLatitude``, ``GpsLongtitude``
  (DJI's spelling; ``GpsLongitude`` is accepted too).
* senseFly XMP (namespace ``http://ns.sensefly.com/sensefly/1.0/``, elements): ``Heading``, ``Height``,
  ``PitchAngle``, ``RollAngle``, ``Latitude``, ``Longitude``.

Conventions
-----------
* :attr:`PhotoMetadata.heading_deg` is the camera heading: the DJI gimbal yaw when present (absolute on
  DJI), else the flight yaw, else the senseFly heading. It is the compass direction the TOP edge of a nadir
  photo faces (see :mod:`wildnav.camera`).
* :attr:`PhotoMetadata.camera_pitch_deg` uses DJI's gimbal convention (-90 = nadir). A senseFly camera is
  fixed looking down, so its camera pitch is ``-90 + PitchAngle`` and its roll ``RollAngle``.
* GPS fields are read for SCORING only; the localizer never uses them to estimate a position.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from datetime import datetime
from pathlib import Path
from typing import Any

from defusedxml import ElementTree
from PIL import Image, UnidentifiedImageError

from wildnav.camera import CameraModel
from wildnav.errors import ImageReadError

log = logging.getLogger(__name__)

DJI_NS = "http://www.dji.com/drone-dji/1.0/"
SENSEFLY_NS = "http://ns.sensefly.com/sensefly/1.0/"

# EXIF tag numbers (Pillow exposes raw numbers in sub-IFDs)
_EXIF_IFD, _GPS_IFD = 0x8769, 0x8825
_MAKE, _MODEL, _DATETIME = 271, 272, 306
_DATETIME_ORIGINAL, _FOCAL_LENGTH, _FOCAL_35MM = 36867, 37386, 41989
_EXIF_WIDTH, _EXIF_HEIGHT = 40962, 40963
_FP_XRES, _FP_RES_UNIT = 41486, 41488
_XMP_TIFF_TAG = 700

_DJI_FIELDS = {
    "GimbalYawDegree": "gimbal_yaw_deg",
    "GimbalPitchDegree": "gimbal_pitch_deg",
    "GimbalRollDegree": "gimbal_roll_deg",
    "FlightYawDegree": "flight_yaw_deg",
    "FlightPitchDegree": "flight_pitch_deg",
    "FlightRollDegree": "flight_roll_deg",
    "RelativeAltitude": "relative_altitude_m",
    "AbsoluteAltitude": "absolute_altitude_m",
    "GpsLatitude": "xmp_latitude",
    "GpsLongtitude": "xmp_longitude",  # sic: DJI's spelling
    "GpsLongitude": "xmp_longitude",
}
_SENSEFLY_FIELDS = {
    "Heading": "sensefly_heading_deg",
    "Height": "sensefly_height_m",
    "PitchAngle": "sensefly_pitch_deg",
    "RollAngle": "sensefly_roll_deg",
    "Latitude": "xmp_latitude",
    "Longitude": "xmp_longitude",
}


@dataclass(frozen=True)
class PhotoMetadata:
    """What a drone photo's file says about its camera and pose (every field optional but the size)."""

    path: str
    width: int
    height: int
    make: str | None = None
    model: str | None = None
    datetime_original: datetime | None = None
    focal_length_mm: float | None = None
    focal_35mm: float | None = None
    focal_plane_px_per_mm: float | None = None  # in the EXIF image-width frame
    exif_width: int | None = None
    gps_latitude: float | None = None
    gps_longitude: float | None = None
    gps_altitude_m: float | None = None
    xmp_latitude: float | None = None
    xmp_longitude: float | None = None
    gimbal_yaw_deg: float | None = None
    gimbal_pitch_deg: float | None = None
    gimbal_roll_deg: float | None = None
    flight_yaw_deg: float | None = None
    flight_pitch_deg: float | None = None
    flight_roll_deg: float | None = None
    relative_altitude_m: float | None = None
    absolute_altitude_m: float | None = None
    sensefly_heading_deg: float | None = None
    sensefly_height_m: float | None = None
    sensefly_pitch_deg: float | None = None
    sensefly_roll_deg: float | None = None
    heading_offset_deg: float = 0.0
    # explicit overrides (e.g. from the original photo_metadata.csv), win over the file's fields
    override_heading_deg: float | None = None
    override_altitude_m: float | None = None

    @property
    def heading_deg(self) -> float | None:
        """Camera heading (deg clockwise from north of the photo's top edge) plus the offset, or None."""
        for value in (self.override_heading_deg, self.gimbal_yaw_deg, self.flight_yaw_deg, self.sensefly_heading_deg):
            if value is not None:
                return (value + self.heading_offset_deg) % 360.0
        return None

    @property
    def altitude_m(self) -> float | None:
        """Height of the camera above the ground (DJI RelativeAltitude, senseFly Height), or None."""
        for value in (self.override_altitude_m, self.relative_altitude_m, self.sensefly_height_m):
            if value is not None and value > 0:
                return value
        return None

    @property
    def camera_pitch_deg(self) -> float:
        """Camera pitch in DJI's convention (-90 = nadir); nadir when unknown."""
        if self.gimbal_pitch_deg is not None:
            return self.gimbal_pitch_deg
        if self.sensefly_pitch_deg is not None:
            return -90.0 + self.sensefly_pitch_deg
        return -90.0

    @property
    def camera_roll_deg(self) -> float:
        """Camera roll (positive tilts the optical axis to the photo's right); 0 when unknown."""
        if self.gimbal_roll_deg is not None:
            return self.gimbal_roll_deg
        if self.sensefly_roll_deg is not None:
            return self.sensefly_roll_deg
        return 0.0

    @property
    def attitude_recorded(self) -> bool:
        """Whether the file records the camera's measured pitch and roll.

        Absent angles are not recorded, and neither is the nominal nadir pair (pitch exactly -90, roll exactly
        0) that gimbals in a locked-nadir mode and many tools write whatever the true attitude: a measured
        attitude almost never rounds to both (``PositionConfig.assumed_tilt_deg`` covers such photos).
        """
        if self.gimbal_pitch_deg is not None:
            return not (self.gimbal_pitch_deg == -90.0 and (self.gimbal_roll_deg or 0.0) == 0.0)
        return self.sensefly_pitch_deg is not None and self.sensefly_roll_deg is not None

    @property
    def latitude(self) -> float | None:
        """Recorded latitude (EXIF GPS, else XMP), for scoring only."""
        return self.gps_latitude if self.gps_latitude is not None else self.xmp_latitude

    @property
    def longitude(self) -> float | None:
        """Recorded longitude (EXIF GPS, else XMP), for scoring only."""
        return self.gps_longitude if self.gps_longitude is not None else self.xmp_longitude

    def with_heading_offset(self, offset_deg: float) -> PhotoMetadata:
        return replace(self, heading_offset_deg=offset_deg)

    def camera(self) -> CameraModel | None:
        """The pinhole camera of the image as stored (its own pixel size), or None when unknown."""
        if self.focal_length_mm and self.focal_plane_px_per_mm:
            scale = self.width / self.exif_width if self.exif_width else 1.0
            f = self.focal_length_mm * self.focal_plane_px_per_mm * scale
            return CameraModel(self.width, self.height, f, f, self.width / 2.0, self.height / 2.0)
        if self.focal_35mm:
            return CameraModel.from_focal_35mm(self.width, self.height, self.focal_35mm)
        return None


def _float(value: Any) -> float | None:
    try:
        if isinstance(value, tuple) and len(value) == 2:  # rational as (num, den)
            value = value[0] / value[1]
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) else None


def _text(value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    text = str(value).strip().strip("\x00").strip()
    return text or None


def parse_exif_datetime(text: str | None) -> datetime | None:
    """``2013:06:04 13:37:29`` (EXIF) or ``2020-06-23 15:17:15`` (DJI) to a naive datetime."""
    text = _text(text)
    if not text:
        return None
    for fmt in ("%Y:%m:%d %H:%M:%S", "%Y-%m-%d %H:%M:%S", "%Y:%m:%d %H:%M:%S.%f", "%Y-%m-%dT%H:%M:%S"):
        try:
            return datetime.strptime(text[:26], fmt)
        except ValueError:
            continue
    return None


def _dms(value: Any, ref: Any) -> float | None:
    try:
        d, m, s = (float(v) for v in value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    deg = d + m / 60.0 + s / 3600.0
    if _text(ref) in ("S", "W"):
        deg = -deg
    return deg if math.isfinite(deg) else None


def _xmp_packet(image: Image.Image) -> bytes | None:
    """The raw XMP packet that Pillow found in the file's segments/tags (JPEG APP1, TIFF tag 700, PNG iTXt)."""
    for key in ("xmp", "XML:com.adobe.xmp"):
        data = image.info.get(key)
        if data:
            return data.encode("utf-8") if isinstance(data, str) else bytes(data)
    tag = getattr(image, "tag_v2", None)
    if tag is not None and _XMP_TIFF_TAG in tag:
        data = tag[_XMP_TIFF_TAG]
        return data.encode("utf-8") if isinstance(data, str) else bytes(data)
    return None


def parse_xmp(packet: bytes) -> dict[str, float]:
    """DJI and senseFly fields of an XMP packet (XML parsed with defusedxml), as PhotoMetadata field names."""
    try:
        root = ElementTree.fromstring(packet.strip(b"\x00 \r\n\t"))
    except Exception as exc:  # defusedxml raises ParseError and its own security errors
        log.warning("unreadable XMP packet: %s", exc)
        return {}
    out: dict[str, float] = {}

    def take(ns_fields: dict[str, str], ns: str, local: str, raw: Any) -> None:
        name = ns_fields.get(local)
        value = _float(_text(raw))
        if name and value is not None and name not in out:
            out[name] = value

    for elem in root.iter():
        for key, raw in elem.attrib.items():
            if key.startswith("{" + DJI_NS + "}"):
                take(_DJI_FIELDS, DJI_NS, key[len(DJI_NS) + 2 :], raw)
            elif key.startswith("{" + SENSEFLY_NS + "}"):
                take(_SENSEFLY_FIELDS, SENSEFLY_NS, key[len(SENSEFLY_NS) + 2 :], raw)
        tag = elem.tag if isinstance(elem.tag, str) else ""
        if tag.startswith("{" + DJI_NS + "}"):
            take(_DJI_FIELDS, DJI_NS, tag[len(DJI_NS) + 2 :], elem.text)
        elif tag.startswith("{" + SENSEFLY_NS + "}"):
            take(_SENSEFLY_FIELDS, SENSEFLY_NS, tag[len(SENSEFLY_NS) + 2 :], elem.text)
    return out


def metadata_from_image(image: Image.Image, path: str | Path) -> PhotoMetadata:
    """Metadata of an already opened Pillow image."""
    width, height = image.size
    fields: dict[str, Any] = {}
    exif = image.getexif()
    sub = exif.get_ifd(_EXIF_IFD) if exif else {}
    gps = exif.get_ifd(_GPS_IFD) if exif else {}
    fields["make"] = _text(exif.get(_MAKE))
    fields["model"] = _text(exif.get(_MODEL))
    fields["datetime_original"] = parse_exif_datetime(sub.get(_DATETIME_ORIGINAL)) or parse_exif_datetime(
        exif.get(_DATETIME)
    )
    fields["focal_length_mm"] = _float(sub.get(_FOCAL_LENGTH))
    f35 = _float(sub.get(_FOCAL_35MM))
    fields["focal_35mm"] = f35 if f35 else None
    exif_w = sub.get(_EXIF_WIDTH)
    fields["exif_width"] = int(exif_w) if isinstance(exif_w, int) and exif_w > 0 else None
    xres, unit = _float(sub.get(_FP_XRES)), sub.get(_FP_RES_UNIT)
    per_mm = {2: 25.4, 3: 10.0, 4: 1.0}.get(int(unit) if isinstance(unit, int) else 2)
    if xres and per_mm and fields["exif_width"]:
        fields["focal_plane_px_per_mm"] = xres / per_mm
    if gps:
        fields["gps_latitude"] = _dms(gps.get(2), gps.get(1))
        fields["gps_longitude"] = _dms(gps.get(4), gps.get(3))
        alt = _float(gps.get(6))
        if alt is not None and gps.get(5) in (1, b"\x01"):
            alt = -alt
        fields["gps_altitude_m"] = alt
    packet = _xmp_packet(image)
    if packet:
        fields.update(parse_xmp(packet))
    return PhotoMetadata(path=str(path), width=width, height=height, **fields)


def read_photo_metadata(path: str | Path) -> PhotoMetadata:
    """Read a photo's metadata; raise :class:`ImageReadError` when the file is not a readable image."""
    try:
        with Image.open(path) as image:
            return metadata_from_image(image, path)
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as exc:
        raise ImageReadError(f"cannot read image {path}: {exc}") from exc
