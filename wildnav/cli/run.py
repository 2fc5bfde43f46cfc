"""``wildnav run``: localize drone photos against a map folder's cached features (:mod:`wildnav.flight`)."""

from __future__ import annotations

from pathlib import Path

import typer
from tqdm import tqdm

from wildnav.cli.app import app
from wildnav.clikit import cli_errors
from wildnav.errors import InvalidInputError
from wildnav.features import configure_threads
from wildnav.features.runtime import DEFAULT_RUNTIME
from wildnav.flight import FlightOptions, FlightSession, MavlinkOptions, ProgressBar


def _echo(text: str, err: bool) -> None:
    typer.echo(text, err=err)


def _progress_bar(total: int) -> ProgressBar:
    return tqdm(total=total, unit="photo", desc="localizing")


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
    device: str = typer.Option("cpu", "--device", help="cpu, cuda[:N] or tensorrt[:N] (ONNX Runtime's CUDA or "
                               "TensorRT provider; torch: cpu or cuda)."),
    runtime: str = typer.Option(DEFAULT_RUNTIME, "--runtime", help="What runs the learned models: torch, onnx (ONNX "
                                "Runtime on the exported models: the bundle's, or `wildnav models export`'s; no torch "
                                "imported), openvino (OpenVINO on the same models) or auto (onnx where onnxruntime "
                                "and the models are present, else openvino, else torch). docs/runtime.md."),
    onnx_dir: Path | None = typer.Option(None, "--onnx-dir", help="Folder of the exported ONNX models (default: "
                                         "$WILDNAV_ONNX_DIR or the user model cache's onnx/)."),
    min_confidence: float = typer.Option(0.5, "--min-confidence", help="Fixes below this become low_confidence."),
    top_k: int = typer.Option(3, "--top-k", help="Tiles passed to the full matcher per photo."),
    threads: int | None = typer.Option(None, "--threads", help="CPU threads for torch/ONNX Runtime/OpenCV."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    follow: Path | None = typer.Option(None, "--follow", help="Localize photos as a camera writes them into this "
                                       "folder (taken once complete), printing one line per photo."),
    follow_timeout: float | None = typer.Option(None, "--follow-timeout", help="With --follow (or --camera): stop "
                                                "after this many seconds without a new photo (default: until "
                                                "Ctrl-C; a video file ends at its last frame)."),
    use_index: bool | None = typer.Option(None, "--index/--no-index", help="Cold-start ranking through the map's "
                                          "tile index (`tilegen index`; --index builds it when missing or stale). "
                                          "Default: use it when the map has an up-to-date one."),
    index_lists: str = typer.Option("disk", "--index-lists", help="Where the tile index's lists wait between "
                                    "searches: disk (a temporary file in $TMPDIR, read back by each search: ~60 MB "
                                    "less on a 1,000-tile map, ~80 ms more a search) or memory."),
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
    mavlink_rate: float | None = typer.Option(None, "--mavlink-rate", min=0.0, help="GPS_INPUT per second, the "
                                              "newest fix propagated between photos (ArduPilot wants >= 5); 0: one "
                                              "per photo. Default: 5 with --follow/--camera, else one per photo."),
    mavlink_velocity: str = typer.Option("autopilot", "--mavlink-velocity", help="How a fix is propagated between "
                                         "photos: autopilot (its own ground velocity), track, or none."),
    mavlink_repeats: str = typer.Option("weighted", "--mavlink-repeats", help="How the bridge weighs the messages "
                                        "it sends from one fix: weighted (the k-th has sqrt(k) x its error, so the EKF "
                                        "counts one fix about once) or equal (each as accurate as the fix)."),
    mount: str = typer.Option("fixed", "--mount", help="fixed (camera strapped to the airframe, looking down, top "
                              "edge forward: telemetry attitude tilts it) or gimbal (kept at nadir)."),
    camera: str | None = typer.Option(None, "--camera", help="Localize frames from a live source through OpenCV: "
                                      "a device index (0), an rtsp:// URL, or a video file (played in real time); "
                                      "or sim:RASTER: frames rendered over RASTER at SITL's true pose (--mavlink)."),
    photometric: str = typer.Option("mild", "--photometric", help="With --camera sim:RASTER: none, mild or strong."),
    rate: float = typer.Option(2.0, "--rate", help="With --camera: frames per second taken (newest frame only)."),
    camera_model: str | None = typer.Option(None, "--camera-model", help="Camera of --camera frames (and of photos "
                                            "without one): a preset (h20t, mavic3, ...) or a JSON file with "
                                            "focal_length_mm and sensor_width_mm."),
    vo_rate: float | None = typer.Option(None, "--vo-rate", min=0.0, help="With --camera and --mavlink: visual "
                                         "odometry (frame-to-frame ground velocity) sent as VISION_SPEED_ESTIMATE "
                                         "this many times a second; 0: off. Default 5 (ArduPilot: VISO_TYPE 1, "
                                         "EK3_SRCn_VELXY 6; docs/mavlink.md)."),
    vo_csv: Path | None = typer.Option(None, "--vo-csv", help="Also write every visual-odometry velocity here."),
) -> None:
    """Localize drone photos against a map's cached features; write one CSV row per photo and a summary."""
    bad = [a for a in ctx.args if a.startswith("-")]
    if bad:
        raise InvalidInputError(f"unknown option(s): {' '.join(bad)}")
    link = None
    if mavlink is not None:
        link = MavlinkOptions(mavlink, no_fix=mavlink_no_fix, message=mavlink_message, gps_id=mavlink_gps_id,
                              sysid=mavlink_sysid, compid=mavlink_compid, max_age_s=mavlink_max_age,
                              rate_hz=mavlink_rate, velocity=mavlink_velocity, repeats=mavlink_repeats)  # fmt: skip
    options = FlightOptions(
        out=out, extractor=extractor, device=device, use_index=use_index, index_lists=index_lists,
        min_confidence=min_confidence,
        top_k=top_k, fmt=fmt, truth=truth, prior=prior, heading_offset=heading_offset, geojson=geojson_path,
        plots=plots, track=track, max_speed=max_speed, follow=follow, camera=camera, rate=rate,
        follow_timeout=follow_timeout, camera_model=camera_model, mount=mount, mavlink=link, photometric=photometric,
        vo_rate=vo_rate, vo_csv=vo_csv, runtime=runtime, onnx_dir=onnx_dir,
    )  # fmt: skip
    flight = FlightSession(map_dir, options, [*photos, *(Path(a) for a in ctx.args)], echo=_echo,
                           progress=_progress_bar if progress else None)  # fmt: skip
    if threads is not None:  # torch's count too when a torch model is loaded (get_extractor applies it then)
        configure_threads(threads, torch_threads=False)
    flight.run()
