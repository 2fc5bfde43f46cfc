"""Drone photo files: finding them, ordering them by capture time, decoding them to RGB arrays."""

from __future__ import annotations

import io
import logging
import math
import os
import re
import sys
import tempfile
import threading
from collections.abc import Iterable
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from wildnav.errors import CorruptImageError, ImageReadError, InvalidInputError
from wildnav.metadata import PhotoMetadata, metadata_from_image

log = logging.getLogger(__name__)

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".mpo", ".png", ".tif", ".tiff")


def find_photos(paths: Iterable[str | Path]) -> list[Path]:
    """Expand files and folders (not recursive) into photo files; raise when a path does not exist."""
    found: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            found.extend(sorted(c for c in p.iterdir() if c.is_file() and c.suffix.lower() in PHOTO_SUFFIXES))
        elif p.is_file():
            found.append(p)
        else:
            raise InvalidInputError(f"photo path {p} does not exist")
    seen: set[Path] = set()
    unique = []
    for p in found:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


def capture_time(path: Path) -> datetime | None:
    """EXIF DateTimeOriginal of a photo, or None when missing or unreadable."""
    try:
        with Image.open(path) as image:
            return metadata_from_image(image, path).datetime_original
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError):
        return None


def order_by_capture_time(paths: Iterable[Path]) -> list[Path]:
    """Photos with a DateTimeOriginal first, in time order (ties by name), then the others by file name."""
    keyed = [(capture_time(p), p) for p in paths]
    timed = sorted((k for k in keyed if k[0] is not None), key=lambda k: (k[0], k[1].name))
    untimed = sorted((k for k in keyed if k[0] is None), key=lambda k: (k[1].name, str(k[1])))
    return [p for _, p in timed + untimed]


def photo_input(
    image_or_path: np.ndarray | str | Path, metadata: PhotoMetadata | None, filename: str | None, min_long_side: int
) -> tuple[np.ndarray, PhotoMetadata | None, str | None]:
    """What a localizer works on, from what it was given: ``(image, metadata, filename)``; a path is decoded (its
    own metadata used when none is given). An unreadable file raises :class:`ImageReadError`."""
    if not isinstance(image_or_path, (str, Path)):
        return np.asarray(image_or_path), metadata, filename
    image, file_meta = load_photo(image_or_path, min_long_side=min_long_side)
    return image, metadata or file_meta, filename or Path(image_or_path).name


def load_photo(path: str | Path, *, min_long_side: int | None = None) -> tuple[np.ndarray, PhotoMetadata]:
    """Decode a photo (JPEG, DJI MPO -> first frame, PNG, TIFF) to HxWx3 uint8 RGB, with its metadata.

    ``min_long_side``: a JPEG may be decoded at 1/2, 1/4 or 1/8 size (libjpeg's DCT scaling) as long as its long
    side stays at least this; the metadata (``width``/``height``) still describes the full-size photo. Raises
    :class:`ImageReadError` for a missing file or one that is not an image, and its subclass
    :class:`CorruptImageError` for an image whose data the decoder reports damaged (truncated, corrupt data).

    The file is decoded once. JPEG pixels come from OpenCV's libjpeg (:func:`decode_jpeg`, which reports
    libjpeg's corrupt-data warnings; Pillow's decoder stays silent about them), the metadata from Pillow.
    """
    try:
        data = Path(path).read_bytes()
        image = Image.open(io.BytesIO(data))
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as exc:
        raise ImageReadError(f"cannot read image {path}: {exc}") from exc
    with image:
        try:
            meta = metadata_from_image(image, path)
            image.seek(0)
        except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as exc:
            raise ImageReadError(f"cannot read image {path}: {exc}") from exc
        if image.format in ("JPEG", "MPO"):
            rgb = decode_jpeg(data, dct_scale(image.size, min_long_side), path)
        else:
            try:
                rgb = _pillow_rgb(image)
            except (OSError, SyntaxError, ValueError) as exc:
                raise CorruptImageError(f"corrupt image {path}: {exc}") from exc
    if rgb.ndim != 3 or rgb.shape[0] < 8 or rgb.shape[1] < 8:
        raise ImageReadError(f"image {path} is too small ({rgb.shape[1]}x{rgb.shape[0]})")
    return np.ascontiguousarray(rgb), meta


def _pillow_rgb(image: Image.Image) -> np.ndarray:
    if image.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        arr = np.asarray(image, dtype=np.float64)
        lo, hi = np.nanpercentile(arr, [1, 99]) if arr.size else (0, 1)
        arr = np.clip((arr - lo) / max(hi - lo, 1e-9) * 255.0, 0, 255).astype(np.uint8)
        return np.repeat(arr[..., None], 3, axis=2)
    return np.asarray(image.convert("RGB"))


def dct_scale(size: tuple[int, int], min_long_side: int | None) -> int:
    """The largest libjpeg DCT scale (1, 2, 4 or 8) that keeps the long side of ``size`` at least
    ``min_long_side`` (the reduction Pillow's ``draft`` picks)."""
    w, h = size
    if not min_long_side or max(w, h) <= min_long_side:
        return 1
    k = min_long_side / max(w, h)
    most = min(w // max(1, math.ceil(w * k)), h // max(1, math.ceil(h * k)))
    return next(s for s in (8, 4, 2, 1) if s <= most)


_IMREAD_SCALED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                  8: cv2.IMREAD_REDUCED_COLOR_8}  # fmt: skip

#: libjpeg's warnings that mean damaged data (jerror.h ``JWRN_*``), as its default message handler prints them
LIBJPEG_CORRUPT = re.compile(
    r"^(?:Corrupt JPEG data: .*|Premature end of JPEG file|Invalid SOS parameters for sequential JPEG"
    r"|Inconsistent progression sequence .*|Application transferred too many scanlines)$",
    re.MULTILINE,
)
_STDERR_LOCK = threading.Lock()


def decode_jpeg(data: bytes, scale: int = 1, path: str | Path = "photo") -> np.ndarray:
    """JPEG bytes to HxWx3 uint8 RGB at 1/``scale`` size (1, 2, 4, 8); EXIF orientation is not applied.

    Raises :class:`CorruptImageError` when libjpeg reports damaged data: OpenCV's decoder leaves libjpeg's
    message handler as it is, which prints the first warning (``Corrupt JPEG data: premature end of data
    segment``, ``... N extraneous bytes before marker 0xd9``, ``Premature end of JPEG file``) on file
    descriptor 2; the decode is run with that descriptor pointed at a scratch file (one decode at a time), and
    whatever else lands there (another thread's output) is passed on to stderr.
    """
    buf = np.frombuffer(data, np.uint8)
    with _STDERR_LOCK, tempfile.TemporaryFile() as sink:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(sink.fileno(), 2)
        try:
            bgr = cv2.imdecode(buf, _IMREAD_SCALED[scale] | cv2.IMREAD_IGNORE_ORIENTATION)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        sink.seek(0)
        said = sink.read().decode("utf-8", "replace")
    warnings = LIBJPEG_CORRUPT.findall(said)
    rest = LIBJPEG_CORRUPT.sub("", said).strip()
    if rest:
        sys.stderr.write(rest + "\n")
    if warnings:
        raise CorruptImageError(f"corrupt image {path}: libjpeg: {warnings[0]}")
    if bgr is None:
        raise CorruptImageError(f"corrupt image {path}: its JPEG data cannot be decoded (truncated or damaged)")
    if bgr.ndim == 2:
        bgr = bgr[..., None]
    return np.ascontiguousarray(np.repeat(bgr, 3, axis=2) if bgr.shape[2] == 1 else bgr[..., 2::-1])
