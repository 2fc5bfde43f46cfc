"""What goes in and out of the localizer: the search prior and the per-photo result."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wildnav.errors import CorruptImageError, ImageReadError, InvalidInputError

FIX = "fix"
UNREADABLE_IMAGE = "no_fix:unreadable_image"  # the file is not an image (or cannot be opened)
CORRUPT_IMAGE = "no_fix:corrupt_image"  # an image whose decoder reports damaged data: never localized


@dataclass(frozen=True)
class Prior:
    """A search disc: ground within ``radius_m`` of ``(latitude, longitude)``; only tiles whose footprint meets it
    are ranked (``wildnav run --prior``, or a flight track's search disc: :mod:`wildnav.prior`)."""

    latitude: float
    longitude: float
    radius_m: float
    # the track's predicted position (lat, lon) and its 1-sigma (m), when a flight track gives one: a fix that
    # lands inside its gate needs no competing tile verified (DecisionConfig.early_stop_track_sigmas)
    predicted: tuple[float, float, float] | None = None

    def __str__(self) -> str:
        return f"{self.latitude:.6f},{self.longitude:.6f},{self.radius_m:.0f}"

    @classmethod
    def parse(cls, text: str) -> Prior:
        """``"LAT,LON,RADIUS_M"`` (``--prior``)."""
        parts = [p for p in text.replace(",", " ").split() if p]
        try:
            lat, lon, radius = (float(p) for p in parts)
        except ValueError:
            raise InvalidInputError(f"--prior must be LAT,LON,RADIUS_M (three numbers), got {text!r}") from None
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise InvalidInputError(f"--prior centre {lat},{lon} is not a valid latitude,longitude")
        if not radius > 0:
            raise InvalidInputError(f"--prior radius must be positive metres, got {radius}")
        return cls(lat, lon, radius)


@dataclass
class MatchDetail:
    """What a hypothesis looked like, for plots: inliers and the photo footprint in tile pixels."""

    tile: str
    photo_points: np.ndarray  # (M, 2) inlier points in ORIGINAL photo pixels
    tile_points: np.ndarray  # (M, 2) inlier points in tile pixels
    footprint_tile_px: np.ndarray  # (4, 2) photo corners TL, TR, BR, BL projected into the tile
    nadir_tile_px: tuple[float, float]
    rotation_deg: float
    work_px_tile_px: float = float("nan")  # tile pixels per working-photo pixel (the homography's mean scale)
    nadir_sigma_px: float = 0.0  # 1-sigma of the homography pose's nadir when it placed the fix (tile px)
    photo_to_tile: np.ndarray | None = None  # (3, 3) homography: ORIGINAL photo px -> tile px (tilegen refresh)
    layer_sigma_m: float = 0.0  # 1-sigma placement of a refreshed layer's imagery (the fixes it was made from)


@dataclass
class LocalizationResult:
    """The answer for one photo. ``latitude``/``longitude`` are set only for a fix; the best guess always."""

    filename: str
    status: str
    latitude: float | None = None
    longitude: float | None = None
    heading_deg: float | None = None
    confidence: float = 0.0
    inliers: int = 0
    tile: str | None = None
    time_s: float = 0.0
    guess_latitude: float | None = None
    guess_longitude: float | None = None
    matches: int = 0
    inlier_ratio: float = 0.0
    second_ratio: float = 0.0
    scale_error: float = float("nan")
    rank_score: float = 0.0
    message: str = ""
    true_latitude: float | None = None
    true_longitude: float | None = None
    error_m: float | None = None  # fix to truth (set when truth is known and there is a fix)
    guess_error_m: float | None = None  # best guess to truth, also for a no_fix
    footprint_lonlat: list[tuple[float, float]] | None = None
    detail: MatchDetail | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def is_fix(self) -> bool:
        return self.status == FIX

    @property
    def reason(self) -> str | None:
        return None if self.is_fix else self.status.split(":", 1)[-1]


def unreadable_result(name: str, exc: ImageReadError, time_s: float = 0.0) -> LocalizationResult:
    """The no_fix of a photo that could not be decoded: ``corrupt_image`` when the decoder reported damaged data
    (:class:`CorruptImageError`), else ``unreadable_image``; the error's text is the message."""
    status = CORRUPT_IMAGE if isinstance(exc, CorruptImageError) else UNREADABLE_IMAGE
    return LocalizationResult(name, status, message=str(exc), time_s=time_s)
