"""Run outputs: ground truth, scoring, results CSV (ours and the original wildnav layout), GeoJSON, summary."""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wildnav.atomic import write_text_atomic
from wildnav.errors import InvalidInputError
from wildnav.geo import distance_m
from wildnav.localize import LocalizationResult

log = logging.getLogger(__name__)

BASE_COLUMNS = (
    "filename",
    "status",
    "latitude",
    "longitude",
    "heading_deg",
    "confidence",
    "inliers",
    "tile",
    "error_m",
    "true_latitude",
    "true_longitude",
    "time_s",
    # issue 6 (appended; the columns above keep their order)
    "speed_mps",
    "course_deg",
    "sigma_m",
)
# issue 22 (appended, after any LIVE_COLUMNS: the columns before keep their positions): which imagery layer gave
# the result, and its homography for `tilegen refresh`
LAYER_COLUMNS = (
    "layer",  # base (the map's original imagery) or the name of a refreshed layer (tilegen refresh)
    "homography",  # 9 numbers, row-major, photo pixel (x, y, 1) of the file as it is -> pixel of `tile`
)
#: the header of a plain results.csv; with --mavlink / --camera it is BASE_COLUMNS, LIVE_COLUMNS, LAYER_COLUMNS
RESULT_COLUMNS = (*BASE_COLUMNS, *LAYER_COLUMNS)
# issue 13: appended after BASE_COLUMNS only by `wildnav run --mavlink` / `--camera` (values from result.extra)
LIVE_COLUMNS = (
    "heading_source",  # xmp | mavlink | none
    "attitude_source",
    "height_source",
    "capture_time",  # UTC, ISO 8601: the photo's capture time (frames: arrival)
    "frame_age_s",  # --camera: arrival to the start of localization
    "mavlink_latency_s",  # arrival to GPS_INPUT sent
)
# The original wildnav's results/calculated_coordinates.csv header.
WILDNAV_COLUMNS = (
    "Filename",
    "Latitude",
    "Longitude",
    "Calculated_Latitude",
    "Calculated_Longitude",
    "Latitude_Error",
    "Longitude_Error",
    "Meters_Error",
    "Corrected",
    "Matched",
)
FORMATS = ("csv", "wildnav")
WRONG_FIX_M = 50.0


@dataclass(frozen=True)
class Truth:
    latitude: float
    longitude: float


def _norm(name: str) -> str:
    return Path(name.strip()).name.lower()


def read_truth(path: str | Path) -> dict[str, Truth]:
    """``filename,latitude,longitude`` CSV or the original ``photo_metadata.csv`` (Filename,Latitude,Longitude,...).

    Keys are lower-case base names. Rows with unreadable numbers are skipped with a warning.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InvalidInputError(f"cannot read truth file {path}: {exc}") from exc
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if not header:
        raise InvalidInputError(f"truth file {path} is empty")
    cols = {h.strip().lower(): i for i, h in enumerate(header)}
    try:
        i_name = cols.get("filename", cols.get("file"))
        i_lat = cols.get("latitude", cols.get("lat"))
        i_lon = cols.get("longitude", cols.get("lon"))
        if i_name is None or i_lat is None or i_lon is None:
            raise KeyError
    except KeyError:
        raise InvalidInputError(
            f"truth file {path} needs columns filename,latitude,longitude (or the original photo_metadata.csv "
            f"layout Filename,Latitude,Longitude,...); found {', '.join(header)}"
        ) from None
    out: dict[str, Truth] = {}
    for lineno, row in enumerate(reader, start=2):
        if not row or not any(c.strip() for c in row):
            continue
        try:
            lat, lon = float(row[i_lat]), float(row[i_lon])
            if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                raise ValueError("out of range")
            out[_norm(row[i_name])] = Truth(lat, lon)
        except (IndexError, ValueError) as exc:
            log.warning("truth file %s line %d skipped: %s", path, lineno, exc)
    return out


def score(result: LocalizationResult, truth: Truth | None) -> LocalizationResult:
    """Fill the truth columns and errors of ``result`` (in place; returned for chaining)."""
    if truth is None:
        return result
    result.true_latitude, result.true_longitude = truth.latitude, truth.longitude
    if result.guess_latitude is not None and result.guess_longitude is not None:
        result.guess_error_m = distance_m(
            result.guess_longitude, result.guess_latitude, truth.longitude, truth.latitude
        )
    if result.is_fix and result.latitude is not None and result.longitude is not None:
        result.error_m = distance_m(result.longitude, result.latitude, truth.longitude, truth.latitude)
    return result


def truth_for(name: str, truth: dict[str, Truth], metadata_truth: Truth | None = None) -> Truth | None:
    """The truth of a photo: from the truth file, else from its own EXIF GPS."""
    return truth.get(_norm(name)) or metadata_truth


def _f(value: float | None, digits: int) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    return f"{value:.{digits}f}"


def result_row(r: LocalizationResult) -> list[str]:
    return [
        r.filename,
        r.status,
        _f(r.latitude, 8),
        _f(r.longitude, 8),
        _f(r.heading_deg, 1),
        _f(r.confidence, 3),
        str(r.inliers),
        r.tile or "",
        _f(r.error_m, 2),
        _f(r.true_latitude, 8),
        _f(r.true_longitude, 8),
        _f(r.time_s, 3),
        _f(r.extra.get("speed_mps"), 2),
        _f(r.extra.get("course_deg"), 1),
        _f(r.extra.get("sigma_m"), 2),
        str(r.extra.get("layer") or ("base" if r.tile else "")),
        homography_text(r.detail.photo_to_tile if r.detail is not None else None),
    ]


def homography_text(h: Any) -> str:
    """A 3x3 homography as 9 space-separated numbers (row-major, scaled so that h[2][2] = 1); empty for None."""
    if h is None:
        return ""
    m = np.asarray(h, np.float64).reshape(3, 3)
    if not np.all(np.isfinite(m)) or abs(m[2, 2]) < 1e-12:
        return ""
    return " ".join(f"{v:.9g}" for v in (m / m[2, 2]).ravel())



def _extra_cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return _f(value, 3)
    return str(value)


def wildnav_row(r: LocalizationResult, corrected: bool = False) -> list[str]:
    lat_err = lon_err = None
    if r.is_fix and r.true_latitude is not None and r.latitude is not None:
        lat_err = r.true_latitude - r.latitude
        lon_err = (r.true_longitude or 0.0) - (r.longitude or 0.0)
    return [
        r.filename,
        _f(r.true_latitude, 8),
        _f(r.true_longitude, 8),
        _f(r.latitude, 8),
        _f(r.longitude, 8),
        _f(lat_err, 8),
        _f(lon_err, 8),
        _f(r.error_m, 2),
        str(bool(corrected)),
        str(r.is_fix),
    ]


def _csv_header(fmt: str, extra_columns: Sequence[str]) -> tuple[str, ...]:
    if fmt not in FORMATS:
        raise InvalidInputError(f"unknown results format {fmt!r}; choose from {', '.join(FORMATS)}")
    return WILDNAV_COLUMNS if fmt == "wildnav" else (*BASE_COLUMNS, *extra_columns, *LAYER_COLUMNS)


def _csv_cells(r: LocalizationResult, fmt: str, corrected: bool, extra_columns: Sequence[str]) -> list[str]:
    if fmt == "wildnav":
        return wildnav_row(r, corrected)
    row, n = result_row(r), len(BASE_COLUMNS)
    return [*row[:n], *(_extra_cell(r.extra.get(c)) for c in extra_columns), *row[n:]]


def results_csv_text(
    results: Sequence[LocalizationResult],
    fmt: str = "csv",
    *,
    corrected: bool = False,
    extra_columns: Sequence[str] = (),
) -> str:
    """The results table; ``extra_columns`` (csv format only, read from each ``result.extra``) come after
    :data:`BASE_COLUMNS`, before :data:`LAYER_COLUMNS`."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_csv_header(fmt, extra_columns))
    w.writerows(_csv_cells(r, fmt, corrected, extra_columns) for r in results)
    return buf.getvalue()


def write_results_csv(
    path: str | Path,
    results: Sequence[LocalizationResult],
    fmt: str = "csv",
    *,
    corrected: bool = False,
    extra_columns: Sequence[str] = (),
) -> Path:
    """Write the results table atomically."""
    write_text_atomic(path, results_csv_text(results, fmt, corrected=corrected, extra_columns=extra_columns))
    return Path(path)


class ResultsTable:
    """The results CSV of a flight that grows a photo at a time: each row is rendered once, when its result is
    added, and :meth:`write` rewrites the file atomically from the rendered rows. :func:`write_results_csv` after
    every photo rendered every row again: 0.11 s a photo after 3,600 photos (bench/RESULTS.md "follow")."""

    def __init__(self, path: str | Path, fmt: str = "csv", *, corrected: bool = False,
                 extra_columns: Sequence[str] = ()) -> None:  # fmt: skip
        self.path, self.fmt, self.corrected, self.extra_columns = Path(path), fmt, corrected, tuple(extra_columns)
        self._lines = [self._line(_csv_header(fmt, self.extra_columns))]

    def __len__(self) -> int:
        return len(self._lines) - 1

    def _line(self, cells: Sequence[str]) -> str:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(cells)
        return buf.getvalue()

    def add(self, result: LocalizationResult) -> None:
        """Render ``result``'s row as it is now (a later change to the result is not seen)."""
        self._lines.append(self._line(_csv_cells(result, self.fmt, self.corrected, self.extra_columns)))

    def write(self) -> Path:
        """Rewrite the file atomically: the header and every row added so far."""
        write_text_atomic(self.path, "".join(self._lines))
        return self.path


def geojson(results: Sequence[LocalizationResult]) -> dict[str, Any]:
    """Fixes and best guesses as points, the fix track and the truth track as lines, fix footprints as polygons."""
    feats: list[dict[str, Any]] = []
    track, truth_track = [], []
    for r in results:
        props = {
            "filename": r.filename,
            "status": r.status,
            "confidence": r.confidence,
            "inliers": r.inliers,
            "tile": r.tile,
            "heading_deg": r.heading_deg,
            "error_m": r.error_m,
            "guess_error_m": r.guess_error_m,
            "time_s": round(r.time_s, 4),
        }
        if r.is_fix and r.latitude is not None and r.longitude is not None:
            feats.append(_point(r.longitude, r.latitude, {"kind": "fix", **props}))
            track.append([r.longitude, r.latitude])
            if r.footprint_lonlat:
                ring = [list(p) for p in r.footprint_lonlat] + [list(r.footprint_lonlat[0])]
                feats.append(
                    {
                        "type": "Feature",
                        "geometry": {"type": "Polygon", "coordinates": [ring]},
                        "properties": {"kind": "footprint", "filename": r.filename},
                    }
                )
        elif r.guess_latitude is not None and r.guess_longitude is not None:
            feats.append(_point(r.guess_longitude, r.guess_latitude, {"kind": "guess", **props}))
        if r.true_latitude is not None and r.true_longitude is not None:
            feats.append(_point(r.true_longitude, r.true_latitude, {"kind": "truth", "filename": r.filename}))
            truth_track.append([r.true_longitude, r.true_latitude])
    for kind, line in (("track", track), ("truth_track", truth_track)):
        if len(line) >= 2:
            feats.append(
                {
                    "type": "Feature",
                    "geometry": {"type": "LineString", "coordinates": line},
                    "properties": {"kind": kind},
                }
            )
    return {"type": "FeatureCollection", "features": feats}


def _point(lon: float, lat: float, props: dict[str, Any]) -> dict[str, Any]:
    return {"type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat]}, "properties": props}


def write_geojson(path: str | Path, results: Sequence[LocalizationResult]) -> Path:
    write_text_atomic(path, json.dumps(geojson(results), indent=1) + "\n")
    return Path(path)


@dataclass
class Summary:
    photos: int
    fixes: int
    with_truth: int
    within_10: int
    within_25: int
    within_50: int
    wrong: int
    mean_error_m: float | None
    median_error_m: float | None
    median_time_s: float | None
    mean_time_s: float | None
    statuses: dict[str, int]

    def lines(self) -> list[str]:
        def pct(n: int) -> str:
            return f"{n} ({100.0 * n / self.with_truth:.0f}%)" if self.with_truth else str(n)

        out = [f"photos: {self.photos}   fixes: {self.fixes}   with truth: {self.with_truth}"]
        if self.with_truth:
            out.append(
                f"within 10 m: {pct(self.within_10)}   25 m: {pct(self.within_25)}   50 m: {pct(self.within_50)}   "
                f"wrong fixes (> {WRONG_FIX_M:.0f} m): {self.wrong}"
            )
            if self.mean_error_m is not None:
                out.append(f"error of fixes: mean {self.mean_error_m:.2f} m   median {self.median_error_m:.2f} m")
        if self.median_time_s is not None:
            out.append(f"time per photo: median {self.median_time_s:.2f} s   mean {self.mean_time_s:.2f} s")
        no_fix = {k: v for k, v in sorted(self.statuses.items()) if k != "fix"}
        if no_fix:
            out.append("no fix: " + ", ".join(f"{k.split(':', 1)[-1]} {v}" for k, v in no_fix.items()))
        return out


def summarize(results: Iterable[LocalizationResult]) -> Summary:
    rs = list(results)
    errors = [r.error_m for r in rs if r.is_fix and r.error_m is not None]
    times = [r.time_s for r in rs]
    statuses: dict[str, int] = {}
    for r in rs:
        statuses[r.status] = statuses.get(r.status, 0) + 1
    return Summary(
        photos=len(rs),
        fixes=sum(r.is_fix for r in rs),
        with_truth=sum(r.true_latitude is not None for r in rs),
        within_10=sum(e <= 10 for e in errors),
        within_25=sum(e <= 25 for e in errors),
        within_50=sum(e <= 50 for e in errors),
        wrong=sum(e > WRONG_FIX_M for e in errors),
        mean_error_m=statistics.fmean(errors) if errors else None,
        median_error_m=statistics.median(errors) if errors else None,
        median_time_s=statistics.median(times) if times else None,
        mean_time_s=statistics.fmean(times) if times else None,
        statuses=statuses,
    )
