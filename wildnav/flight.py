"""A flight as a library API: photos or live frames in; fixes out to the results CSV, the track and the autopilot.

:class:`FlightSession` is what ``wildnav run`` does after parsing its options::

    session = FlightSession("maps/field", FlightOptions(extractor="sift", out="results.csv"), ["flight/"])
    results = session.run()

Per photo (:meth:`FlightSession.process`): the search disc (``prior`` or the track's), the localizer, the
flight tracker, the live session (telemetry in, ``GPS_INPUT`` out), the score against the truth, and the
results CSV rewritten. A live source (``follow``: a folder a camera writes into; ``camera``: OpenCV frames at
``rate``) is followed until ``follow_timeout`` or Ctrl-C. At the end: GeoJSON, plots and the summary.

Nothing is printed: the notes, warnings, per-photo lines and summary go to ``echo(text, err)`` (default: this
module's logger at INFO level) and a progress bar only where ``progress`` makes one.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

import wildnav.accuracy  # noqa: F401  (imported now, not inside the first fix's latency)
from wildnav.errors import InvalidInputError
from wildnav.features.runtime import DEFAULT_RUNTIME, RUNTIMES
from wildnav.follow import follow_folder, photo_line
from wildnav.framesource import Frame, FrameGrabber, frame_metadata, frames_at_rate, load_camera_spec, parse_source
from wildnav.gpsbridge import DEFAULT_RATE_HZ, BridgeConfig, GpsBridge
from wildnav.live import LiveSession
from wildnav.localize import LocalizationResult, Prior, build_localizer, localize_file
from wildnav.localize.factory import DEFAULT_INDEX_LISTS
from wildnav.localize.result import CORRUPT_IMAGE, UNREADABLE_IMAGE
from wildnav.mavlink import MESSAGES, NO_FIX_POLICIES, MavlinkLink, parse_url
from wildnav.odometry import DEFAULT_RATE_HZ as VO_RATE_HZ
from wildnav.odometry import OdometryConfig, VisualOdometry
from wildnav.photos import find_photos, order_by_capture_time
from wildnav.plots import make_plots
from wildnav.prior import map_centre
from wildnav.results import (
    FORMATS,
    LIVE_COLUMNS,
    ResultsTable,
    Summary,
    Truth,
    read_truth,
    score,
    summarize,
    truth_for,
    write_geojson,
    write_results_csv,
)
from wildnav.simcamera import DEFAULT_SIZE, SIMSTATE_HZ, SimCamera, camera_from_spec, is_sim_source
from wildnav.telemetry import MOUNTS, Telemetry
from wildnav.tracking import FlightTracker, capture_seconds, prior_disc

log = logging.getLogger(__name__)
LINK_WAIT_S = 3.0  # with a MAVLink link: how long to wait for the autopilot's telemetry before the first photo

Echo = Callable[[str, bool], None]  # echo(text, err): err for notes and warnings (the CLI's stderr)


class ProgressBar(Protocol):
    """What :class:`FlightSession` calls on a progress bar (a ``tqdm`` bar has it)."""

    def update(self, n: int = 1) -> Any: ...
    def set_postfix_str(self, s: str = "") -> Any: ...
    def close(self) -> Any: ...


@dataclass(frozen=True)
class MavlinkOptions:
    """The MAVLink link (:class:`wildnav.mavlink.MavlinkLink`): a fix per photo out, telemetry in."""

    url: str  # a pymavlink connection: udpout:127.0.0.1:14550, udpin:0.0.0.0:14551, tcp:HOST:PORT, /dev/ttyAMA0,921600
    no_fix: str = "report"  # a no_fix sends GPS_INPUT fix_type 1 (report) or nothing (silent)
    message: str = "gps_input"  # or global_position_sensor (PX4)
    gps_id: int = 0
    sysid: int = 1
    compid: int = 191
    max_age_s: float = 1.0  # telemetry further than this from a photo's capture time is not used
    rate_hz: float | None = None  # GPS_INPUT rate between fixes (wildnav.gpsbridge); 0: one per photo;
    # None: DEFAULT_RATE_HZ for a live source (follow, camera), one per photo for photo files
    velocity: str = "autopilot"  # how the bridge propagates a fix: autopilot, track or none
    repeats: str = "weighted"  # the bridge's k-th message from one fix has sqrt(k) x its error (equal: 1 x)


REPEATS = {"weighted": True, "equal": False}  # --mavlink-repeats: BridgeConfig.repeat_inflation


def bridge_config(m: MavlinkOptions, rate_hz: float) -> BridgeConfig:
    """The GPS bridge's configuration from the link's options (checked)."""
    if m.repeats not in REPEATS:
        raise InvalidInputError(f"--mavlink-repeats must be one of {', '.join(REPEATS)}, got {m.repeats!r}")
    return BridgeConfig(rate_hz=rate_hz, velocity=m.velocity, repeat_inflation=REPEATS[m.repeats])


@dataclass(frozen=True)
class FlightOptions:
    """Everything of a flight but the map and the photos (the options of ``wildnav run``, same defaults)."""

    out: str | Path | None = None  # results CSV, rewritten atomically after every photo (None: not written)
    extractor: str = "aliked"  # the map's feature caches; "A+B": a photo A cannot fix is tried with B
    device: str = "cpu"
    use_index: bool | None = None  # the map's tile index: True (build when missing), None (when fresh), False
    index_lists: str = DEFAULT_INDEX_LISTS  # where the index's lists wait between searches: disk or memory
    min_confidence: float = 0.5
    top_k: int = 3
    fmt: str = "csv"  # csv or wildnav (the original layout)
    truth: str | Path | None = None  # CSV filename,latitude,longitude; None: the photos' own EXIF GPS
    prior: Prior | str | None = None  # search disc, or "LAT,LON,RADIUS_M"
    heading_offset: float = 0.0
    geojson: str | Path | None = None
    plots: str | Path | None = None
    track: bool | None = None  # None: on for a live source (follow, camera), off otherwise
    max_speed: float = 25.0  # m/s
    follow: str | Path | None = None  # a folder a camera writes into
    camera: str | None = None  # OpenCV source: a device index, an rtsp:// URL, a video file; sim:RASTER (SITL)
    photometric: str = "mild"  # sim:RASTER frames: none, mild or strong photometric change
    rate: float = 2.0  # camera frames per second taken
    follow_timeout: float | None = None  # live source: stop after this many seconds without a new photo
    camera_model: str | None = None  # preset or JSON file: camera of frames and of photos without one
    mount: str = "fixed"  # fixed or gimbal
    mavlink: MavlinkOptions | None = None
    vo_rate: float | None = None  # visual odometry (VISION_SPEED_ESTIMATE) per second; 0: off; None: on at
    # wildnav.odometry.DEFAULT_RATE_HZ with --camera and --mavlink (GPS_INPUT) and a camera model
    vo_csv: str | Path | None = None  # every odometry velocity also written here
    runtime: str = DEFAULT_RUNTIME  # the learned models on torch, onnx (ONNX Runtime) or auto (docs/runtime.md)
    onnx_dir: str | Path | None = None  # the exported models (default: wildnav.features.onnx_models.default_onnx_dir)

    @property
    def live(self) -> bool:
        """Photos come from a live source (``follow`` or ``camera``)."""
        return self.follow is not None or self.camera is not None


def _log_echo(text: str, err: bool) -> None:
    log.info("%s", text)


class FlightSession:
    """One flight: ``FlightSession(map_dir, options, photos).run()``, or a Python loop of :meth:`process`.

    ``photos``: files or folders (expanded, in capture-time order); None with a live source or for
    :meth:`process`. The options and inputs are checked here (:class:`~wildnav.errors.InvalidInputError`); the map
    is loaded by :meth:`open`. As a context manager: ``open`` on entry; on exit the link, camera and CSV are
    closed, and, without an exception, the GeoJSON, plots and summary are written.
    """

    def __init__(
        self,
        map_dir: str | Path,
        options: FlightOptions | None = None,
        photos: Iterable[str | Path] | None = None,
        *,
        echo: Echo | None = None,
        progress: Callable[[int], ProgressBar] | None = None,
    ) -> None:
        o = self.options = options if options is not None else FlightOptions()
        self.map_dir = map_dir
        self._echo = echo if echo is not None else _log_echo
        self._progress = progress
        if o.fmt not in FORMATS:
            raise InvalidInputError(f"--format must be one of {', '.join(FORMATS)}, got {o.fmt!r}")
        if not 0.0 <= o.min_confidence <= 1.0:
            raise InvalidInputError(f"--min-confidence must be in [0, 1], got {o.min_confidence}")
        if o.mount not in MOUNTS:
            raise InvalidInputError(f"--mount must be one of {', '.join(MOUNTS)}, got {o.mount!r}")
        if not o.rate > 0:
            raise InvalidInputError(f"--rate must be positive, got {o.rate}")
        if o.vo_rate:
            OdometryConfig(rate_hz=o.vo_rate)  # checks the rate
        if o.runtime not in RUNTIMES:
            raise InvalidInputError(f"--runtime must be one of {', '.join(RUNTIMES)}, got {o.runtime!r}")
        prior = o.prior
        self.prior: Prior | None = Prior.parse(prior) if isinstance(prior, str) and prior else prior or None
        self.truth: dict[str, Truth] = read_truth(o.truth) if o.truth else {}
        given = list(photos) if photos is not None else []
        if o.camera is not None and (given or o.follow is not None):
            raise InvalidInputError("--camera takes frames from a live source: give it without --photos or --follow")
        self.paths: list[Path] = []  # the photos given (with a follow folder: counted, not localized)
        if given or (photos is not None and not o.live):
            self.paths = order_by_capture_time(find_photos(given))
        if o.follow is not None and not Path(o.follow).is_dir():
            raise InvalidInputError(f"--follow {o.follow}: not a folder")
        if not self.paths and photos is not None and not o.live:
            raise InvalidInputError("no photos found (JPEG, MPO, PNG or TIFF files or folders of them)")
        self.sim = is_sim_source(o.camera)
        if self.sim and o.mavlink is None:
            raise InvalidInputError("--camera sim:RASTER photographs the simulator's true pose: it needs --mavlink")
        model = o.camera_model or ("h20t" if self.sim else None)  # sim frames: the demo's camera by default
        self.camera_spec = load_camera_spec(model) if model else None
        if o.mavlink is not None:  # before the (slow) map load: a typo in the link is one error line at once
            parse_url(o.mavlink.url)
            if o.mavlink.no_fix not in NO_FIX_POLICIES:
                raise InvalidInputError(f"--mavlink-no-fix must be one of {', '.join(NO_FIX_POLICIES)}")
            if o.mavlink.message not in MESSAGES:
                raise InvalidInputError(f"--mavlink-message must be one of {', '.join(MESSAGES)}")
            if o.mavlink.rate_hz is not None and o.mavlink.rate_hz < 0:
                raise InvalidInputError(f"--mavlink-rate must be >= 0, got {o.mavlink.rate_hz:g}")
            bridge_config(o.mavlink, o.mavlink.rate_hz or DEFAULT_RATE_HZ)  # checks the bridge's options
        self.track = o.live if o.track is None else o.track
        self.results: list[LocalizationResult] = []
        self._table: ResultsTable | None = None
        self.localizer: Any = None
        self.tracker: FlightTracker | None = None
        self.live_session: LiveSession | None = None
        self.grabber: FrameGrabber | SimCamera | None = None
        self.bridge: GpsBridge | None = None
        self.odometry: VisualOdometry | None = None
        self._stream: Iterable[Path | Frame] = []
        self._bar: ProgressBar | None = None
        self._done_paths: list[Path] = []
        self._missing_truth: list[str] = []
        self._state = "new"  # new -> open -> closed -> finished

    # -- the flight -------------------------------------------------------------------------------------------

    def run(self) -> list[LocalizationResult]:
        """Localize every photo (or the live source until its timeout or Ctrl-C); returns the results."""
        with self:
            try:
                for item in self._stream:
                    self.process(item)
            except KeyboardInterrupt:
                if not self.options.live:
                    raise
                self._echo("stopped (Ctrl-C)", True)
        return self.results

    def open(self) -> FlightSession:
        """Load the map's localizer; make the tracker, the MAVLink link, the camera and the photo stream."""
        if self._state != "new":
            return self
        o = self.options
        localizer, ranking_note = build_localizer(
            self.map_dir, o.extractor, o.device, o.use_index, min_confidence=o.min_confidence, top_k=o.top_k,
            runtime=o.runtime, onnx_dir=o.onnx_dir, index_lists=o.index_lists,
        )  # fmt: skip
        self.localizer = localizer
        source_note = (f", following {o.follow}" if o.follow else
                       f", frames from {o.camera} at {o.rate:g} Hz" if o.camera else "")  # fmt: skip
        self._echo(
            f"map {localizer.manifest.name}: {len(localizer.tiles)} tiles ({o.extractor} caches loaded in "
            f"{localizer.load_time_s:.2f} s); {len(self.paths)} photos" + source_note,
            True,
        )
        self._echo(ranking_note, True)
        search = self.prior
        self.tracker = FlightTracker(
            localizer.manifest.gsd_m, track=self.track, max_speed_mps=o.max_speed,
            prior=search,
            time_resolution_s=0.01 if o.camera is not None else 1.0,  # frames are stamped on arrival, not by EXIF
            origin=map_centre(localizer.manifest),
        )  # fmt: skip
        if o.mavlink is not None or o.camera is not None or self.camera_spec is not None:
            link = self._start_link()
            self.live_session = LiveSession(link, self.camera_spec, o.mount, bridge=self._start_bridge(link))
        self._state = "open"
        if o.camera is not None:
            link = self.live_session.link if self.live_session is not None else None
            if self.sim and link is not None and self.camera_spec is not None:
                cam = SimCamera(o.camera, camera_from_spec(self.camera_spec, DEFAULT_SIZE), link.telemetry,
                                mount=o.mount, photometric=o.photometric)  # fmt: skip
                link.listeners.append(cam.on_message)
                self.grabber = cam
            else:
                self.grabber = FrameGrabber(parse_source(o.camera))
            try:
                self.grabber.start()
            except BaseException:
                self.grabber = None
                self._close()
                raise
            self._start_odometry(self.grabber)
            self._stream = frames_at_rate(self.grabber, o.rate, idle_timeout_s=o.follow_timeout)
        elif o.follow is not None:
            self._stream = follow_folder(o.follow, idle_timeout_s=o.follow_timeout)
        else:
            self._stream = self.paths
        if self._progress is not None and not o.live:  # a live source prints one line per photo instead
            self._bar = self._progress(len(self.paths))
        return self

    def _start_link(self) -> MavlinkLink | None:
        m = self.options.mavlink
        if m is None:
            return None
        link = MavlinkLink(
            m.url, telemetry=Telemetry(max_age_s=m.max_age_s), source_system=m.sysid, source_component=m.compid,
            gps_id=m.gps_id, no_fix=m.no_fix, message=m.message,
            extra_streams={"SIMSTATE": SIMSTATE_HZ} if self.sim else None,
        ).start()  # fmt: skip
        rate = self._bridge_rate()
        self._echo(f"mavlink {m.url}: heartbeat 1 Hz, {m.message} " + (
            f"at {rate:g} Hz (the newest fix propagated with the {m.velocity} velocity)" if rate else "per photo"),
            True)  # fmt: skip
        if not link.wait_for_autopilot(LINK_WAIT_S):
            self._echo(f"warning: nothing heard from {m.url} in {LINK_WAIT_S:g} s; going on without telemetry "
                       "until it comes", True)  # fmt: skip
        return link

    def _bridge_rate(self) -> float:
        m = self.options.mavlink
        if m is None or m.message != "gps_input":
            return 0.0
        return m.rate_hz if m.rate_hz is not None else DEFAULT_RATE_HZ if self.options.live else 0.0

    def _start_bridge(self, link: MavlinkLink | None) -> GpsBridge | None:
        m, rate = self.options.mavlink, self._bridge_rate()
        if link is None or m is None or not rate:
            return None
        self.bridge = GpsBridge(link, bridge_config(m, rate), no_fix=m.no_fix).start()
        return self.bridge

    def _odometry_rate(self) -> float:
        o = self.options
        if o.vo_rate is not None:
            return o.vo_rate
        m = o.mavlink
        return VO_RATE_HZ if o.camera is not None and m is not None and m.message == "gps_input" else 0.0

    def _start_odometry(self, grabber: FrameGrabber | SimCamera) -> None:
        rate, session, spec = self._odometry_rate(), self.live_session, self.camera_spec
        if not rate or session is None or session.link is None:
            if (self.options.vo_rate or self.options.vo_csv) and self.options.mavlink is None:
                self._echo("warning: --vo-rate / --vo-csv need --mavlink: no visual odometry", True)
            return
        if spec is None:
            self._echo("warning: no visual odometry: it needs the camera's model (--camera-model)", True)
            return
        link = session.link
        self.odometry = VisualOdometry(
            grabber, lambda size: camera_from_spec(spec, size), link.telemetry,
            lambda v: link.send_vision_speed(v.t, v.vn, v.ve, v.vd, v.sigma_mps),
            config=OdometryConfig(rate_hz=rate), mount=self.options.mount, csv_path=self.options.vo_csv,
        ).start()  # fmt: skip
        self._echo(f"visual odometry: VISION_SPEED_ESTIMATE at up to {rate:g} Hz", True)

    def process(self, item: str | Path | Frame) -> LocalizationResult:
        """Localize one photo file or frame: track it, send it, score it, rewrite the CSV; returns its result."""
        if self._state == "new":
            self.open()
        if self._state != "open" or self.tracker is None:
            raise RuntimeError("the flight is closed")
        o, session, search, track = self.options, self.live_session, self.prior, self.track
        arrival = time.monotonic()
        if isinstance(item, Frame):
            t = item.arrival_s if track else None
            capture_s, arrival = item.arrival_s, item.arrival_mono
            started: float | None = time.monotonic()
            meta = frame_metadata(item, None)
            if session is not None:
                meta = session.fill(meta, capture_s)
            if o.heading_offset:
                meta = meta.with_heading_offset(o.heading_offset)
            result = self.localizer.localize(item.image, meta, prior_disc(self.tracker, t, search) if track else search,
                                             filename=item.name)  # fmt: skip
            name = item.name
        else:
            path = Path(item)
            t = capture_seconds(path) if track else None
            capture_s = None  # the session takes it from the photo's metadata
            started = None
            fill = session.fill if session is not None else None
            result = localize_file(self.localizer, path, heading_offset_deg=o.heading_offset,
                                   prior=prior_disc(self.tracker, t, search) if track else search, fill_metadata=fill)
            self._done_paths.append(path)
            name = path.name
        self.tracker.process(result, t)
        if session is not None:
            session.finish(result, arrival, started, capture_s)
        meta_truth = None
        lat, lon = result.extra.get("exif_latitude"), result.extra.get("exif_longitude")
        if lat is not None and lon is not None:
            meta_truth = Truth(lat, lon)
        truth_row = truth_for(name, self.truth, None if o.truth else meta_truth)
        if o.truth and truth_row is None:
            self._missing_truth.append(name)
        score(result, truth_row)
        if result.status in (UNREADABLE_IMAGE, CORRUPT_IMAGE):  # one line naming the file and what is wrong
            self._echo(f"warning: {result.message}", True)
        if not o.plots:
            drop_inlier_points(result)
        self.results.append(result)
        self._save()
        if o.live:
            self._echo(photo_line(result), False)
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix_str(f"{name}: {result.status}")
        return result

    def close(self) -> list[LocalizationResult]:
        """End the flight: close the bar, camera and link, save the CSV; then GeoJSON, plots and the summary."""
        self._close()
        return self._finish()

    def summary(self) -> Summary:
        """The summary of the results so far (photos, fixes, errors against the truth, times, no_fix reasons)."""
        return summarize(self.results)

    def __enter__(self) -> FlightSession:
        return self.open()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._close()
        if exc_type is None:
            self._finish()

    # -- internals --------------------------------------------------------------------------------------------

    @property
    def _extra_columns(self) -> Sequence[str]:
        return LIVE_COLUMNS if (self.options.mavlink is not None or self.options.camera is not None) else ()

    def _save(self, final: bool = False) -> None:
        """Rewrite the results CSV: after a photo from the rows rendered so far (each row rendered once), at the
        end from the results as they are then."""
        o = self.options
        if o.out is None:
            return
        if final:
            write_results_csv(o.out, self.results, o.fmt, corrected=bool(o.heading_offset),
                              extra_columns=self._extra_columns)  # fmt: skip
            return
        table = self._table
        if table is None or len(table) > len(self.results):
            table = self._table = ResultsTable(o.out, o.fmt, corrected=bool(o.heading_offset),
                                               extra_columns=self._extra_columns)  # fmt: skip
        for r in self.results[len(table):]:
            table.add(r)
        table.write()

    def _close(self) -> None:
        if self._state != "open":
            return
        self._state = "closed"
        if self._bar is not None:
            self._bar.close()
        if self.odometry is not None:
            self.odometry.close()
        if self.grabber is not None:
            self.grabber.stop()
        if self.live_session is not None:
            self.live_session.close()
        if self.results:
            self._save(final=True)

    def _finish(self) -> list[LocalizationResult]:
        if self._state != "closed":
            return self.results
        self._state = "finished"
        o, echo = self.options, self._echo
        if o.mavlink is not None and self.live_session is not None and self.live_session.link is not None:
            st, message = self.live_session.link.stats, o.mavlink.message
            echo(f"mavlink: sent {st.sent[message]} {message}, {st.sent['heartbeat']} heartbeats; received "
                 f"{sum(st.received.values())} messages; {st.dropped} dropped; {st.reconnects} reconnects",
                 True)  # fmt: skip
        if self.bridge is not None:
            echo(f"gps bridge: {self.bridge.sent} GPS_INPUT at {self.bridge.config.rate_hz:g} Hz "
                 f"({self.bridge.sent_no_fix} of them NO_FIX)", True)  # fmt: skip
        if self.odometry is not None:
            echo(f"visual odometry: {self.odometry.estimates} velocities sent, {self.odometry.failed} frame pairs "
                 "without one", True)  # fmt: skip
        if self.grabber is not None:
            echo(f"camera: {self.grabber.frames_read} frames read, {self.grabber.frames_taken} localized", True)
        if self._missing_truth:
            missing = self._missing_truth
            shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
            echo(f"warning: {len(missing)} photo(s) have no row in {o.truth}: {shown}", True)
        if o.geojson:
            write_geojson(o.geojson, self.results)
        if o.plots:
            written = make_plots(o.plots, self.results, self.localizer, self._done_paths)
            echo(f"wrote {len(written)} figure(s) to {o.plots}", True)
        for line in self.summary().lines():
            echo(line, False)
        if o.out is not None:
            echo(f"results: {o.out}", False)
        return self.results


def drop_inlier_points(result: LocalizationResult) -> None:
    """Forget a result's inlier pairs once its sigma is known (the tracker computed it) and nothing else will read
    them: only the plots' match pictures do. Every CSV column, the homography included, stays. A long ``--follow``
    flight keeps every result for its CSV, and their inliers grew its RSS by about 50 MB in 30 minutes at 2 Hz
    (bench/RESULTS.md "follow")."""
    detail = result.detail
    if detail is not None and len(detail.photo_points):
        detail.photo_points = detail.photo_points[:0].copy()
        detail.tile_points = detail.tile_points[:0].copy()

