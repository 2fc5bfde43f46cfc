"""Drone photo files: finding them, ordering them by capture time, decoding them to RGB arrays."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from datetime import datetime
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from wildnav.errors import ImageReadError, InvalidInputError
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

    ``min_long_side``: a JPEG may be decoded at 1/2, 1/4 or 1/8 size (libjpeg's DCT scaling, Pillow's
    ``draft``) as long as its long side stays at least this; the metadata (``width``/``height``) still
    describes the full-size photo. Raises :class:`ImageReadError` for a missing, corrupt or truncated file.
    """
    try:
        with Image.open(path) as image:
            meta = metadata_from_image(image, path)
            image.seek(0)
            if min_long_side and image.format in ("JPEG", "MPO") and max(image.size) > min_long_side:
                k = min_long_side / max(image.size)
                image.draft("RGB", (max(1, math.ceil(image.size[0] * k)), max(1, math.ceil(image.size[1] * k))))
            if image.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
                arr = np.asarray(image, dtype=np.float64)
                lo, hi = np.nanpercentile(arr, [1, 99]) if arr.size else (0, 1)
                arr = np.clip((arr - lo) / max(hi - lo, 1e-9) * 255.0, 0, 255).astype(np.uint8)
                rgb = np.repeat(arr[..., None], 3, axis=2)
            else:
                rgb = np.asarray(image.convert("RGB"))
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as exc:
        raise ImageReadError(f"cannot read image {path}: {exc}") from exc
    if rgb.ndim != 3 or rgb.shape[0] < 8 or rgb.shape[1] < 8:
        raise ImageReadError(f"image {path} is too small ({rgb.shape[1]}x{rgb.shape[0]})")
    return np.ascontiguousarray(rgb), meta
