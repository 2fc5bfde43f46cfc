"""A simulated flight: photos along a path, each rendered at its pose with photometric change, written as DJI-like
JPEGs with ``truth.csv`` beside them (the package docstring, :mod:`wildnav.simulate`, explains the geometry)."""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

from wildnav.atomic import atomic_open
from wildnav.camera import CameraModel, camera_preset
from wildnav.errors import InvalidInputError
from wildnav.exif_writer import DroneTags, write_drone_jpeg
from wildnav.photometric import LEVELS, apply_photometric, draw_params
from wildnav.simulate.change import changed_share, check_state_for, season_shift, world_in_state
from wildnav.simulate.paths import Waypoint, plan_path
from wildnav.simulate.render import ViewPose, photo_pixels_to_map, render_view
from wildnav.simulate.source import GeoSource
from wildnav.world.state import WorldState

log = logging.getLogger(__name__)


TRUTH_NAME = "truth.csv"
TRUTH_COLUMNS = (
    "filename", "latitude", "longitude", "altitude_m", "heading_deg", "pitch_deg", "roll_deg",
    "recorded_heading_deg", "recorded_pitch_deg", "recorded_roll_deg", "center_latitude", "center_longitude",
    "gsd_m", "valid_fraction", "photometric", "jpeg_quality",
)
STATE_COLUMNS = ("season", "sun_elevation_deg", "sun_azimuth_deg", "change", "changed_share")
# camera preset -> (EXIF make, EXIF model, physical focal length in mm)
CAMERA_IDENTITY: dict[str, tuple[str, str, float]] = {
    "h20t": ("DJI", "ZH20T", 4.5),
    "h20t-small": ("DJI", "ZH20T", 4.5),
    "mavic3": ("DJI", "L2D-20c", 12.29),
    "phantom4": ("DJI", "FC6310", 8.8),
}
FLIGHT_START = datetime(2022, 6, 15, 10, 0, 0)




@dataclass
class SimulatedPhoto:
    """One written photo and its true pose."""

    path: Path
    latitude: float
    longitude: float
    altitude_m: float
    heading_deg: float
    pitch_deg: float
    roll_deg: float
    recorded_heading_deg: float
    recorded_pitch_deg: float
    recorded_roll_deg: float
    center_latitude: float
    center_longitude: float
    gsd_m: float
    valid_fraction: float
    photometric: str
    jpeg_quality: int
    extra: dict[str, Any] = field(default_factory=dict)

    def truth_row(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("extra")
        d["filename"] = self.path.name
        d.pop("path")
        return {k: (f"{v:.9f}" if k in ("latitude", "longitude", "center_latitude", "center_longitude")
                    else f"{v:.4f}" if isinstance(v, float) else v) for k, v in d.items()}


def resolve_camera(name: str, width: int | None) -> CameraModel:
    """A preset camera, optionally resized to ``width`` pixels."""
    return camera_preset(name, width=width if width else None)


def simulate_flight(
    raster_or_map: str | Path,
    out_dir: str | Path,
    *,
    path: str = "lawnmower",
    count: int = 15,
    altitude_m: float = 120.0,
    camera: str = "h20t",
    width: int | None = 1024,
    heading_noise_deg: float = 5.0,
    heading_bias_deg: float = 0.0,
    tilt_noise_deg: float = 2.5,
    photometric: str = "mild",
    seed: int = 0,
    gps: bool = False,
    record_tilt: bool = False,
    ground_elevation_m: float = 25.0,
    progress: bool = False,
    waypoints: Sequence[Waypoint] | None = None,
    state: WorldState | None = None,
    interval_s: float = 3.0,
) -> list[SimulatedPhoto]:
    """Simulate a flight over a raster or map folder; write ``DJI_0001.JPG``... and ``truth.csv`` in ``out_dir``.

    The true heading follows the path; the recorded heading (XMP ``GimbalYawDegree``) adds a constant
    ``heading_bias_deg`` and Gaussian noise of ``heading_noise_deg``. The true gimbal pitch/roll deviate
    from nadir by Gaussian ``tilt_noise_deg``; the XMP records the commanded ``-90.00`` / ``+0.00`` unless
    ``record_tilt``. ``gps`` adds the true position to EXIF GPS and the XMP. ``state`` photographs another
    season, sun or changed ground (:mod:`wildnav.simulate.change`; a procedural world is rendered in that state,
    any other raster gets the season's colour shift only); ``truth.csv`` then also has the columns
    :data:`STATE_COLUMNS`. ``interval_s``: seconds between the photos' capture times.
    """
    if photometric not in LEVELS:
        raise InvalidInputError(f"--photometric must be one of {', '.join(LEVELS)}, got {photometric!r}")
    if not 1.0 <= altitude_m <= 5000.0:
        raise InvalidInputError(f"--altitude must be in [1, 5000] m, got {altitude_m}")
    if heading_noise_deg < 0 or tilt_noise_deg < 0:
        raise InvalidInputError("--heading-noise and --tilt-noise must be >= 0")
    if camera not in CAMERA_IDENTITY:
        raise InvalidInputError(f"unknown camera {camera!r}; choose from {sorted(CAMERA_IDENTITY)}")
    cam = resolve_camera(camera, width)
    make, model, focal_mm = CAMERA_IDENTITY[camera]
    focal_35 = round(cam.fx / math.hypot(cam.width, cam.height) * math.hypot(36.0, 24.0))
    out = Path(out_dir)
    source_path, shift = Path(raster_or_map), None
    if state is not None and not state.is_default:
        if check_state_for(source_path, state):
            source_path = world_in_state(source_path, state, progress=progress)
        else:
            shift = state.season
    out.mkdir(parents=True, exist_ok=True)
    photos: list[SimulatedPhoto] = []
    with GeoSource(source_path) as source:
        wps = list(waypoints) if waypoints is not None else plan_path(
            source, path, count, cam, altitude_m, tilt_noise_deg, seed)
        it: Any = enumerate(wps)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, total=len(wps), desc="simulate", unit="photo")
        for i, wp in it:
            rng = np.random.default_rng([seed, i, 7])
            pitch = -90.0 + float(rng.normal(0, tilt_noise_deg)) if tilt_noise_deg else -90.0
            roll = float(rng.normal(0, tilt_noise_deg)) if tilt_noise_deg else 0.0
            alt = altitude_m if wp.altitude_m is None else wp.altitude_m
            view = ViewPose(wp.lon, wp.lat, alt, wp.heading_deg, pitch, roll)
            rendered = render_view(source, cam, view)
            params = draw_params(photometric, rng)
            image = rendered.image if shift is None else season_shift(rendered.image, shift, rendered.valid)
            image = apply_photometric(image, params, rendered.valid)
            rec_heading = wp.heading_deg + heading_bias_deg + float(rng.normal(0, heading_noise_deg))
            rec_pitch, rec_roll = (round(pitch, 1), round(roll, 1)) if record_tilt else (-90.0, 0.0)
            tags = DroneTags(
                make=make, model=model, focal_length_mm=focal_mm, focal_35mm=focal_35,
                taken=FLIGHT_START + timedelta(seconds=interval_s * i + seed % 1000),
                gimbal_yaw_deg=rec_heading, gimbal_pitch_deg=rec_pitch, gimbal_roll_deg=rec_roll,
                flight_yaw_deg=rec_heading, flight_pitch_deg=float(rng.normal(0, 2.0)),
                flight_roll_deg=float(rng.normal(0, 2.0)), relative_altitude_m=alt,
                absolute_altitude_m=alt + ground_elevation_m,
                latitude=wp.lat if gps else None, longitude=wp.lon if gps else None,
            )
            photo_path = out / f"DJI_{i + 1:04d}.JPG"
            write_drone_jpeg(photo_path, image, tags, params.jpeg_quality)
            photos.append(SimulatedPhoto(
                path=photo_path, latitude=wp.lat, longitude=wp.lon, altitude_m=alt,
                heading_deg=wp.heading_deg % 360, pitch_deg=pitch, roll_deg=roll,
                recorded_heading_deg=rec_heading % 360, recorded_pitch_deg=rec_pitch, recorded_roll_deg=rec_roll,
                center_latitude=rendered.center_lonlat[1], center_longitude=rendered.center_lonlat[0],
                gsd_m=rendered.gsd_m, valid_fraction=float(rendered.valid.mean()), photometric=photometric,
                jpeg_quality=params.jpeg_quality,
                extra=_state_row(state, source_path, cam, view, source) if state is not None else {},
            ))
    write_truth(out / TRUTH_NAME, photos)
    log.info("simulated %d photos in %s", len(photos), out)
    return photos


def _state_row(state: WorldState, world: Path, cam: CameraModel, view: ViewPose, source: GeoSource) -> dict[str, Any]:
    """The truth's state columns of one photo: the state, and the share of its footprint on changed ground."""
    gu, gv = np.meshgrid(np.linspace(0, cam.width, 9), np.linspace(0, cam.height, 9))
    xy = photo_pixels_to_map(cam, view, source.crs, gu.ravel(), gv.ravel())
    share = changed_share(world, (np.asarray(xy[0]), np.asarray(xy[1]))) if world.is_file() else 0.0
    return {"season": state.season, "sun_elevation_deg": f"{state.sun_elevation_deg:g}",
            "sun_azimuth_deg": f"{state.sun_azimuth_deg:.2f}", "change": f"{state.change:g}",
            "changed_share": f"{share:.3f}"}  # fmt: skip


def write_truth(path: str | Path, photos: Sequence[SimulatedPhoto]) -> Path:
    """``truth.csv``: one row per photo, columns :data:`TRUTH_COLUMNS` (then :data:`STATE_COLUMNS` for a flight in
    another state)."""
    extra = [k for k in STATE_COLUMNS if photos and k in photos[0].extra]
    with atomic_open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=[*TRUTH_COLUMNS, *extra], lineterminator="\n")
        w.writeheader()
        for p in photos:
            w.writerow({**p.truth_row(), **{k: p.extra[k] for k in extra}})
    return Path(path)


def read_truth(path: str | Path) -> dict[str, dict[str, str]]:
    """``truth.csv`` as ``{filename: row}``."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise InvalidInputError(f"cannot read truth file {path}: {exc}") from exc
    if rows and not {"filename", "latitude", "longitude"} <= set(rows[0]):
        raise InvalidInputError(f"{path} lacks the filename, latitude, longitude columns")
    return {r["filename"]: r for r in rows}
