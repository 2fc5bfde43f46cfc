"""``wildnav run``: localize drone photos against a map folder's cached features."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import typer

from wildnav.cli.app import app
from wildnav.clikit import cli_errors
from wildnav.errors import InvalidInputError
from wildnav.telemetry import MOUNTS

log = logging.getLogger(__name__)
LINK_WAIT_S = 3.0  # with --mavlink: how long to wait for the autopilot's telemetry before the first photo


@app.command(context_settings={"allow_extra_args": True})
@cli_errors
def run(
    ctx: typer.Context,
    map_dir: Path = typer.Option(..., "--map", help="Map folder (made by `tilegen build`), unpacked flight bundle, "
                                 "or NAME.wnav bundle file (read in place, checked as it is read)."),
    photos: list[Path] = typer.Option(
        [], "--photos", help="Photo files or folders (JPEG/MPO, PNG, TIFF): --photos A B C or repeated."
    ),
    out: Path = typer.Option(..., "--out", help="Results CSV (written atomically, updated after every photo)."),
    extractor: str = typer.Option("aliked", "--extractor", help="Feature configuration of the map's caches; "
                                  "A+B (e.g. aliked+disk): a photo A cannot fix is tried with B (the map needs both)."),
    truth: Path | None = typer.Option(
        None, "--truth", help="Truth CSV filename,latitude,longitude (or the original photo_metadata.csv)."
    ),
    prior: str | None = typer.Option(
        None, "--prior", help="LAT,LON,RADIUS_M: rank only tiles whose footprint meets this disc."
    ),
    heading_offset: float = typer.Option(0.0, "--heading-offset", help="Degrees added to every photo's heading."),
    geojson_path: Path | None = typer.Option(None, "--geojson", help="Write fixes, best guesses and truth as GeoJSON."),
    plots: Path | None = typer.Option(None, "--plots", help="Folder for the track/error figures and match pictures."),
    fmt: str = typer.Option("csv", "--format", help="csv (wildnav run columns) or wildnav (original layout)."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    min_confidence: float = typer.Option(0.5, "--min-confidence", help="Fixes below this become low_confidence."),
    top_k: int = typer.Option(3, "--top-k", help="Tiles passed to the full matcher per photo."),
    threads: int | None = typer.Option(None, "--threads", help="CPU threads for torch/OpenCV."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    follow: Path | None = typer.Option(None, "--follow", help="Localize photos as a camera writes them into this "
                                       "folder (taken once complete), printing one line per photo."),
    follow_timeout: float | None = typer.Option(None, "--follow-timeout", help="With --follow (or --camera): stop "
                                                "after this many seconds without a new photo (default: until "
                                                "Ctrl-C; a video file ends at its last frame)."),
    use_index: bool | None = typer.Option(None, "--index/--no-index", help="Cold-start ranking through the map's "
                                          "tile index (`tilegen index`; --index builds it when missing or stale). "
                                          "Default: use it when the map has an up-to-date one."),
    track: bool | None = typer.Option(None, "--track/--no-track", help="The photos are a flight (capture times): "
                                      "search near the last fix and reject fixes the constant-velocity track rules "
                                      "out. Default: on with --follow, off otherwise."),
    max_speed: float = typer.Option(25.0, "--max-speed", help="Maximum ground speed in m/s (search disc, track)."),
    mavlink: str | None = typer.Option(None, "--mavlink", help="Send each fix to the autopilot as GPS_INPUT and "
                                       "take heading/attitude/height it lacks from the autopilot's telemetry: a "
                                       "pymavlink connection (udpout:127.0.0.1:14550, udpin:0.0.0.0:14551, "
                                       "tcp:HOST:PORT, /dev/ttyAMA0,921600). See docs/mavlink.md."),
    mavlink_no_fix: str = typer.Option("report", "--mavlink-no-fix", help="A no_fix sends GPS_INPUT fix_type 1 "
                                       "(report) or nothing (silent)."),
    mavlink_message: str = typer.Option("gps_input", "--mavlink-message", help="gps_input (ArduPilot GPSn_TYPE=14) "
                                        "or global_position_sensor (PX4 auxiliary global position)."),
    mavlink_gps_id: int = typer.Option(0, "--mavlink-gps-id", min=0, max=255, help="GPS_INPUT gps_id: the GPS "
                                       "instance set to MAV (0 for GPS1_TYPE=14, 1 for GPS2_TYPE=14)."),
    mavlink_sysid: int = typer.Option(1, "--mavlink-sysid", min=1, max=255, help="Our MAVLink system id."),
    mavlink_compid: int = typer.Option(191, "--mavlink-compid", min=1, max=255, help="Our MAVLink component id "
                                       "(191 = onboard computer)."),
    mavlink_max_age: float = typer.Option(1.0, "--mavlink-max-age", min=0.0, help="Telemetry more than this many "
                                          "seconds from a photo's capture time is not used."),
    mount: str = typer.Option("fixed", "--mount", help="fixed (camera strapped to the airframe, looking down, top "
                              "edge forward: telemetry attitude tilts it) or gimbal (kept at nadir)."),
    camera: str | None = typer.Option(None, "--camera", help="Localize frames from a live source through OpenCV: "
                                      "a device index (0), an rtsp:// URL, or a video file (played in real time)."),
    rate: float = typer.Option(2.0, "--rate", help="With --camera: frames per second taken (newest frame only)."),
    camera_model: str | None = typer.Option(None, "--camera-model", help="Camera of --camera frames (and of photos "
                                            "without one): a preset (h20t, mavic3, ...) or a JSON file with "
                                            "focal_length_mm and sensor_width_mm."),
) -> None:
    """Localize drone photos against a map's cached features; write one CSV row per photo and a summary."""
    from wildnav.framesource import Frame, FrameGrabber, frame_metadata, frames_at_rate, load_camera_spec, parse_source
    from wildnav.live import LiveSession
    from wildnav.localize import Prior, localize_file
    from wildnav.photos import find_photos, order_by_capture_time
    from wildnav.results import (
        FORMATS,
        LIVE_COLUMNS,
        Truth,
        read_truth,
        score,
        summarize,
        truth_for,
        write_geojson,
        write_results_csv,
    )

    extra = list(ctx.args)
    bad = [a for a in extra if a.startswith("-")]
    if bad:
        raise InvalidInputError(f"unknown option(s): {' '.join(bad)}")
    if fmt not in FORMATS:
        raise InvalidInputError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if not 0.0 <= min_confidence <= 1.0:
        raise InvalidInputError(f"--min-confidence must be in [0, 1], got {min_confidence}")
    if mount not in MOUNTS:
        raise InvalidInputError(f"--mount must be one of {', '.join(MOUNTS)}, got {mount!r}")
    if not rate > 0:
        raise InvalidInputError(f"--rate must be positive, got {rate}")
    search = Prior.parse(prior) if prior else None
    truth_table = read_truth(truth) if truth else {}
    given = [*photos, *(Path(a) for a in extra)]
    if camera is not None and (given or follow is not None):
        raise InvalidInputError("--camera takes frames from a live source: give it without --photos or --follow")
    live_source = follow is not None or camera is not None
    paths = order_by_capture_time(find_photos(given)) if given or not live_source else []
    if follow is not None and not follow.is_dir():
        raise InvalidInputError(f"--follow {follow}: not a folder")
    if not paths and not live_source:
        raise InvalidInputError("no photos found (JPEG, MPO, PNG or TIFF files or folders of them)")
    camera_spec = load_camera_spec(camera_model) if camera_model else None
    if mavlink is not None:  # before the (slow) map load: a typo in the link is one error line at once
        from wildnav.mavlink import MESSAGES, NO_FIX_POLICIES, parse_url

        parse_url(mavlink)
        if mavlink_no_fix not in NO_FIX_POLICIES:
            raise InvalidInputError(f"--mavlink-no-fix must be one of {', '.join(NO_FIX_POLICIES)}")
        if mavlink_message not in MESSAGES:
            raise InvalidInputError(f"--mavlink-message must be one of {', '.join(MESSAGES)}")
    if threads is not None:
        from wildnav.features import configure_threads

        configure_threads(threads)
    from wildnav.follow import follow_folder, photo_line
    from wildnav.localize import build_localizer
    from wildnav.prior import map_centre
    from wildnav.tracking import FlightTracker, capture_seconds, prior_disc

    localizer, ranking_note = build_localizer(
        map_dir, extractor, device, use_index, min_confidence=min_confidence, top_k=top_k
    )
    source_note = f", following {follow}" if follow else f", frames from {camera} at {rate:g} Hz" if camera else ""
    typer.echo(
        f"map {localizer.manifest.name}: {len(localizer.tiles)} tiles ({extractor} caches loaded in "
        f"{localizer.load_time_s:.2f} s); {len(paths)} photos" + source_note,
        err=True,
    )
    typer.echo(ranking_note, err=True)
    track = live_source if track is None else track
    tracker = FlightTracker(
        localizer.manifest.gsd_m, track=track, max_speed_mps=max_speed,
        prior=search,
        time_resolution_s=0.01 if camera is not None else 1.0,  # frames are stamped on arrival, not by EXIF
        origin=map_centre(localizer.manifest),
    )  # fmt: skip
    session = None
    if mavlink is not None or camera is not None or camera_spec is not None:
        link = None
        if mavlink is not None:
            import wildnav.accuracy  # noqa: F401  (imported now, not inside the first fix's latency)
            from wildnav.mavlink import MavlinkLink
            from wildnav.telemetry import Telemetry

            link = MavlinkLink(
                mavlink, telemetry=Telemetry(max_age_s=mavlink_max_age), source_system=mavlink_sysid,
                source_component=mavlink_compid, gps_id=mavlink_gps_id, no_fix=mavlink_no_fix,
                message=mavlink_message,
            ).start()  # fmt: skip
            typer.echo(f"mavlink {mavlink}: heartbeat 1 Hz, {mavlink_message} per photo", err=True)
            if not link.wait_for_autopilot(LINK_WAIT_S):
                typer.echo(f"warning: nothing heard from {mavlink} in {LINK_WAIT_S:g} s; going on without "
                           "telemetry until it comes", err=True)  # fmt: skip
        session = LiveSession(link, camera_spec, mount)
    extra_columns = LIVE_COLUMNS if (mavlink is not None or camera is not None) else ()
    grabber = None
    if camera is not None:
        grabber = FrameGrabber(parse_source(camera))
        try:
            grabber.start()
        except BaseException:
            if session is not None:
                session.close()
            raise
        stream: Any = frames_at_rate(grabber, rate, idle_timeout_s=follow_timeout)
    elif follow is not None:
        stream = follow_folder(follow, idle_timeout_s=follow_timeout)
    else:
        stream = paths
    if live_source:
        progress = False  # one line per photo instead
    done_paths = []
    results = []
    missing_truth = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(paths), unit="photo", desc="localizing")

    def save() -> None:
        write_results_csv(out, results, fmt, corrected=bool(heading_offset), extra_columns=extra_columns)

    try:
        for item in stream:
            arrival = time.monotonic()
            if isinstance(item, Frame):
                t = item.arrival_s if track else None
                capture_s, arrival = item.arrival_s, item.arrival_mono
                started = time.monotonic()
                meta = frame_metadata(item, None)
                if session is not None:
                    meta = session.fill(meta, capture_s)
                if heading_offset:
                    meta = meta.with_heading_offset(heading_offset)
                result = localizer.localize(item.image, meta, prior_disc(tracker, t, search) if track else search,
                                            filename=item.name)  # fmt: skip
                name = item.name
            else:
                path = item
                t = capture_seconds(path) if track else None
                capture_s = None  # the session takes it from the photo's metadata
                started = None
                fill = session.fill if session is not None else None
                result = localize_file(localizer, path, heading_offset_deg=heading_offset,
                                       prior=prior_disc(tracker, t, search) if track else search, fill_metadata=fill)
                done_paths.append(path)
                name = path.name
            tracker.process(result, t)
            if session is not None:
                session.finish(result, arrival, started, capture_s)
            meta_truth = None
            lat, lon = result.extra.get("exif_latitude"), result.extra.get("exif_longitude")
            if lat is not None and lon is not None:
                meta_truth = Truth(lat, lon)
            truth_row = truth_for(name, truth_table, None if truth else meta_truth)
            if truth and truth_row is None:
                missing_truth.append(name)
            score(result, truth_row)
            if result.status == "no_fix:unreadable_image":
                typer.echo(f"warning: {result.message}", err=True)
            results.append(result)
            save()
            if live_source:
                typer.echo(photo_line(result))
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"{name}: {result.status}")
    except KeyboardInterrupt:
        if not live_source:
            raise
        typer.echo("stopped (Ctrl-C)", err=True)
    finally:
        if bar is not None:
            bar.close()
        if grabber is not None:
            grabber.stop()
        if session is not None:
            session.close()
        if results:
            save()
    if session is not None and session.link is not None:
        st = session.link.stats
        typer.echo(
            f"mavlink: sent {st.sent[mavlink_message]} {mavlink_message}, {st.sent['heartbeat']} heartbeats; "
            f"received {sum(st.received.values())} messages; {st.dropped} dropped; {st.reconnects} reconnects",
            err=True,
        )
    if grabber is not None:
        typer.echo(f"camera: {grabber.frames_read} frames read, {grabber.frames_taken} localized", err=True)
    if missing_truth:
        shown = ", ".join(missing_truth[:5]) + (" ..." if len(missing_truth) > 5 else "")
        typer.echo(f"warning: {len(missing_truth)} photo(s) have no row in {truth}: {shown}", err=True)
    if geojson_path:
        write_geojson(geojson_path, results)
    if plots:
        from wildnav.plots import make_plots

        written = make_plots(plots, results, localizer, done_paths)
        typer.echo(f"wrote {len(written)} figure(s) to {plots}", err=True)
    for line in summarize(results).lines():
        typer.echo(line)
    typer.echo(f"results: {out}")
