"""What ``wildnav run --mavlink`` / ``--camera`` adds to each photo: telemetry in, the fix out, extra CSV cells.

Per photo (or live frame) :class:`LiveSession`

1. :meth:`~LiveSession.fill` completes the photo's metadata from the autopilot's telemetry at the photo's
   capture time (:func:`wildnav.telemetry.fill_metadata`) and, when the photo has no camera model of its own,
   from ``--camera-model``;
2. :meth:`~LiveSession.finish` sends the result to the autopilot (one ``GPS_INPUT``) and records the
   ``LIVE_COLUMNS`` of :mod:`wildnav.results` in ``result.extra``.

Capture time of a photo file (:func:`photo_time`): its EXIF ``DateTimeOriginal`` (read as the machine's local
time, like the flight tracker) when it has one, else its modification time. A live frame's is its arrival.
An unreadable photo (never filled) gets the time it was processed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from wildnav.framesource import camera_fields
from wildnav.metadata import PhotoMetadata
from wildnav.telemetry import Sources, Telemetry, fill_metadata


def photo_time(meta: PhotoMetadata) -> float:
    """POSIX seconds of a photo's capture: its EXIF DateTimeOriginal (as local time, like the flight tracker),
    else the file's modification time, else now."""
    if meta.datetime_original is not None:
        return meta.datetime_original.timestamp()
    try:
        return Path(meta.path).stat().st_mtime
    except OSError:
        return time.time()


def iso_utc(unix_s: float) -> str:
    return datetime.fromtimestamp(unix_s, tz=timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


@dataclass
class LiveSession:
    """Glue between the run loop, the MAVLink link (may be None) and the ``--camera-model`` (may be None)."""

    link: Any = None  # wildnav.mavlink.MavlinkLink
    camera_spec: dict[str, float] | None = None
    mount: str = "fixed"
    bridge: Any = None  # wildnav.gpsbridge.GpsBridge: GPS_INPUT at the autopilot's rate instead of one per photo
    sources: dict[str, Sources] = field(default_factory=dict)
    captures: dict[str, float] = field(default_factory=dict)

    @property
    def telemetry(self) -> Telemetry | None:
        return self.link.telemetry if self.link is not None else None

    def fill(self, meta: PhotoMetadata, capture_s: float | None = None) -> PhotoMetadata:
        """``meta`` completed from telemetry at ``capture_s`` (default: :func:`photo_time`) and from the camera
        model; remembers the sources and the capture time for :meth:`finish`."""
        if capture_s is None:
            capture_s = photo_time(meta)
        if self.camera_spec is not None and meta.camera() is None:
            meta = replace(meta, **camera_fields(self.camera_spec, meta.width))
        meta, src = fill_metadata(meta, self.telemetry, capture_s, mount=self.mount)
        self.sources[Path(meta.path).name] = src
        self.captures[Path(meta.path).name] = capture_s
        return meta

    def finish(
        self, result: Any, arrival_mono: float, started_mono: float | None = None, capture_s: float | None = None
    ) -> None:
        """Send ``result`` to the autopilot and fill its live CSV cells (``capture_s``: as given to :meth:`fill`)."""
        src = self.sources.pop(result.filename, None) or Sources()
        remembered = self.captures.pop(result.filename, None)
        capture_s = capture_s if capture_s is not None else remembered if remembered is not None else time.time()
        result.extra.update(src.as_extra())
        result.extra["capture_time"] = iso_utc(capture_s)
        if started_mono is not None:
            result.extra["frame_age_s"] = started_mono - arrival_mono
        if self.bridge is not None:
            if self.bridge.update(result, capture_s):
                result.extra["mavlink_latency_s"] = time.monotonic() - arrival_mono
        elif self.link is not None and self.link.publish(result, capture_s):
            result.extra["mavlink_latency_s"] = time.monotonic() - arrival_mono

    def close(self) -> None:
        if self.bridge is not None:
            self.bridge.close()
        if self.link is not None:
            self.link.close()
