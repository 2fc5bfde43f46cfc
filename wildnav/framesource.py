"""Frames from a live source (OpenCV ``VideoCapture``) taken at a fixed rate, newest frame only.

A grabber thread reads the source continuously and keeps ONLY the newest frame, stamped with its arrival
time; the consumer takes the newest frame it has not seen yet every ``1 / rate`` seconds (at once when the
previous frame took longer than a period to localize). So frames never queue up: a frame is at most one
source frame interval old when it is taken, whatever the localization time.

Sources (:func:`parse_source`): a device index (``0`` = ``/dev/video0`` through V4L2), a stream URL
(``rtsp://...``, ``http://...``), or a video file. A video file is played in real time (at its frame rate) so
that it behaves like a camera; it ends at its last frame. A live source that fails is reopened every second.

Camera models (:func:`camera_metadata`): a preset of :data:`wildnav.camera.CAMERA_PRESETS` (``h20t``,
``mavic3``, ...: its diagonal field of view) or a JSON file with ``focal_length_mm`` and ``sensor_width_mm``
(the sensor width the frame's width covers), or ``diagonal_fov_deg``, or ``focal_35mm``.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wildnav.camera import CAMERA_PRESETS, FULL_FRAME_DIAGONAL_MM
from wildnav.errors import InvalidInputError
from wildnav.metadata import PhotoMetadata

log = logging.getLogger(__name__)

REOPEN_S = 1.0
DEFAULT_FILE_FPS = 25.0


@dataclass(frozen=True)
class Frame:
    """One frame: RGB pixels, its sequence number in the source and its arrival time."""

    index: int
    image: np.ndarray  # (H, W, 3) uint8 RGB
    arrival_s: float  # wall clock (POSIX seconds)
    arrival_mono: float  # time.monotonic() at arrival

    @property
    def name(self) -> str:
        return f"frame_{self.index:06d}"


def parse_source(text: str) -> int | str:
    """A device index for a plain number, else the string (URL or file path) as OpenCV takes it."""
    text = text.strip()
    if not text:
        raise InvalidInputError("--camera needs a source: a device index (0), an rtsp:// URL or a video file")
    return int(text) if text.isdigit() else text


class FrameGrabber:
    """Reads a source in a thread and keeps only its newest frame (see module docstring)."""

    def __init__(self, source: int | str, *, realtime: bool | None = None) -> None:
        self.source = source
        self.is_file = isinstance(source, str) and Path(source).is_file()
        self.realtime = self.is_file if realtime is None else realtime
        self.frames_read = 0
        self.frames_taken = 0
        self.fps: float | None = None
        self._cap: Any = None
        self._latest: Frame | None = None
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._finished = False
        self._thread: threading.Thread | None = None

    def _open(self) -> Any:
        import cv2

        cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            cap.release()
            return None
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps = fps if fps and math.isfinite(fps) and 0 < fps < 1000 else None
        return cap

    def start(self) -> FrameGrabber:
        """Open the source (raise :class:`InvalidInputError` when it cannot be opened) and start reading."""
        if isinstance(self.source, str) and not self.is_file and "://" not in self.source:
            raise InvalidInputError(f"--camera {self.source}: no such file, and not a device index or URL")
        self._cap = self._open()
        if self._cap is None:
            raise InvalidInputError(f"--camera {self.source}: OpenCV cannot open it")
        self._thread = threading.Thread(target=self._run, name="frame-grabber", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def __enter__(self) -> FrameGrabber:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def finished(self) -> bool:
        """True once a video file has been read to its end (or the grabber was stopped)."""
        return self._finished

    def _run(self) -> None:
        import cv2

        period = 1.0 / (self.fps or DEFAULT_FILE_FPS) if self.realtime else 0.0
        t0 = time.monotonic()
        try:
            while not self._stop.is_set():
                if self._cap is None:
                    if self._stop.wait(REOPEN_S):
                        break
                    self._cap = self._open()
                    continue
                ok, bgr = self._cap.read()
                if not ok or bgr is None:
                    if self.is_file:
                        break
                    log.warning("camera %s: no frame; reopening", self.source)
                    self._cap.release()
                    self._cap = None
                    continue
                if period:  # play a file at its frame rate, like a camera
                    due = t0 + self.frames_read * period
                    if self._stop.wait(max(0.0, due - time.monotonic())):
                        break
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if bgr.ndim == 3 else cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
                frame = Frame(self.frames_read, rgb, time.time(), time.monotonic())
                self.frames_read += 1
                with self._cond:
                    self._latest = frame  # the previous one, if never taken, is dropped: no backlog
                    self._cond.notify_all()
        finally:
            with self._cond:
                self._finished = True
                self._cond.notify_all()

    def odometry_frame(self, width: int) -> tuple[float, np.ndarray] | None:
        """The newest frame's arrival time and grey pixels resized to ``width`` (for :mod:`wildnav.odometry`;
        the frame stays there for :meth:`newest`)."""
        import cv2

        with self._cond:
            frame = self._latest
        if frame is None:
            return None
        h, w = frame.image.shape[:2]
        gray = cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
        if w != width:
            gray = cv2.resize(gray, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
        return frame.arrival_s, gray

    def newest(self, after: int, timeout_s: float) -> Frame | None:
        """The newest frame with an index above ``after``, waiting up to ``timeout_s``; None if none came."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._latest is None or self._latest.index <= after:
                left = deadline - time.monotonic()
                if left <= 0 or self._finished or self._stop.is_set():
                    return None
                self._cond.wait(left)
            self.frames_taken += 1
            return self._latest


def frames_at_rate(
    grabber: FrameGrabber, rate_hz: float, *, idle_timeout_s: float | None = None, stop: threading.Event | None = None
) -> Iterator[Frame]:
    """Take the newest frame every ``1 / rate_hz`` s (at once when the consumer was slower than that)."""
    if not rate_hz > 0:
        raise InvalidInputError(f"--rate must be positive, got {rate_hz}")
    period = 1.0 / rate_hz
    last = -1
    next_t = time.monotonic()
    last_frame_t = time.monotonic()
    while stop is None or not stop.is_set():
        wait = next_t - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        frame = grabber.newest(last, timeout_s=0.5)
        if frame is None:
            if grabber.finished:
                return
            if idle_timeout_s is not None and time.monotonic() - last_frame_t > idle_timeout_s:
                log.info("no frame from %s for %.0f s: stop", grabber.source, idle_timeout_s)
                return
            continue
        last = frame.index
        last_frame_t = taken = time.monotonic()
        yield frame
        next_t = taken + period  # when the consumer took longer than a period, the next take is at once


# -- camera models ---------------------------------------------------------------------------------------------
def _focal_35mm_from_fov(diagonal_fov_deg: float) -> float:
    if not 1.0 < diagonal_fov_deg < 179.0:
        raise InvalidInputError(f"diagonal field of view must be in (1, 179) degrees, got {diagonal_fov_deg}")
    return FULL_FRAME_DIAGONAL_MM / (2.0 * math.tan(math.radians(diagonal_fov_deg) / 2.0))


def load_camera_spec(spec: str) -> dict[str, float]:
    """``{"focal_35mm": ...}`` or ``{"focal_length_mm": ..., "sensor_width_mm": ...}`` for a preset or JSON file."""
    if spec in CAMERA_PRESETS:
        return {"focal_35mm": _focal_35mm_from_fov(CAMERA_PRESETS[spec][2])}
    path = Path(spec)
    if not path.is_file():
        raise InvalidInputError(f"--camera-model {spec}: not a preset ({', '.join(sorted(CAMERA_PRESETS))}) "
                                "nor a JSON file")  # fmt: skip
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InvalidInputError(f"--camera-model {spec}: cannot read JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise InvalidInputError(f"--camera-model {spec}: expected a JSON object")

    def num(key: str) -> float | None:
        v = data.get(key)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise InvalidInputError(f"--camera-model {spec}: {key} must be a positive number, got {v!r}")
        return float(v)

    f_mm, sw_mm, fov, f35 = num("focal_length_mm"), num("sensor_width_mm"), num("diagonal_fov_deg"), num("focal_35mm")
    if f_mm is not None and sw_mm is not None:
        return {"focal_length_mm": f_mm, "sensor_width_mm": sw_mm}
    if fov is not None:
        return {"focal_35mm": _focal_35mm_from_fov(fov)}
    if f35 is not None:
        return {"focal_35mm": f35}
    raise InvalidInputError(f"--camera-model {spec}: give focal_length_mm and sensor_width_mm, or diagonal_fov_deg, "
                            "or focal_35mm")  # fmt: skip


def camera_fields(spec: dict[str, float], width: int) -> dict[str, Any]:
    """:class:`PhotoMetadata` fields describing the camera of a ``width``-pixel-wide image."""
    if "focal_35mm" in spec:
        return {"focal_35mm": spec["focal_35mm"]}
    return {"focal_length_mm": spec["focal_length_mm"], "focal_plane_px_per_mm": width / spec["sensor_width_mm"],
            "exif_width": width}  # fmt: skip


def frame_metadata(frame: Frame, spec: dict[str, float] | None) -> PhotoMetadata:
    """The metadata of a live frame: its size and the camera model (no pose: that comes from telemetry)."""
    h, w = frame.image.shape[:2]
    return PhotoMetadata(path=frame.name, width=w, height=h, **(camera_fields(spec, w) if spec else {}))
