"""``wildnav run``: localize drone photos against a map folder's cached features."""

from __future__ import annotations

import logging
from pathlib import Path

import typer

from wildnav.cli.app import app
from wildnav.cli.common import cli_errors
from wildnav.errors import InvalidInputError

log = logging.getLogger(__name__)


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
    extractor: str = typer.Option("aliked", "--extractor", help="Feature configuration of the map's caches."),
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
    follow_timeout: float | None = typer.Option(None, "--follow-timeout", help="With --follow: stop after this many "
                                                "seconds without a new photo (default: until Ctrl-C)."),
    use_index: bool | None = typer.Option(None, "--index/--no-index", help="Cold-start ranking through the map's "
                                          "tile index (`tilegen index`; --index builds it when missing or stale). "
                                          "Default: use it when the map has an up-to-date one."),
    track: bool | None = typer.Option(None, "--track/--no-track", help="The photos are a flight (capture times): "
                                      "search near the last fix and reject fixes the constant-velocity track rules "
                                      "out. Default: on with --follow, off otherwise."),
    max_speed: float = typer.Option(25.0, "--max-speed", help="Maximum ground speed in m/s (search disc, track)."),
) -> None:
    """Localize drone photos against a map's cached features; write one CSV row per photo and a summary."""
    from wildnav.localize import Prior, localize_file
    from wildnav.photos import find_photos, order_by_capture_time
    from wildnav.results import (
        FORMATS,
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
    search = Prior.parse(prior) if prior else None
    truth_table = read_truth(truth) if truth else {}
    given = [*photos, *(Path(a) for a in extra)]
    paths = order_by_capture_time(find_photos(given)) if given or follow is None else []
    if follow is not None and not follow.is_dir():
        raise InvalidInputError(f"--follow {follow}: not a folder")
    if not paths and follow is None:
        raise InvalidInputError("no photos found (JPEG, MPO, PNG or TIFF files or folders of them)")
    if threads is not None:
        from wildnav.features import configure_threads

        configure_threads(threads)
    from wildnav.follow import follow_folder, photo_line
    from wildnav.index import indexed_localizer
    from wildnav.prior import SearchDisc
    from wildnav.tracking import FlightTracker, capture_seconds, prior_disc

    localizer, ranking_note = indexed_localizer(
        map_dir, extractor, device, use_index, min_confidence=min_confidence, top_k=top_k
    )
    typer.echo(
        f"map {localizer.manifest.name}: {len(localizer.tiles)} tiles ({extractor} caches loaded in "
        f"{localizer.load_time_s:.2f} s); {len(paths)} photos" + (f", following {follow}" if follow else ""),
        err=True,
    )
    typer.echo(ranking_note, err=True)
    track = follow is not None if track is None else track
    tracker = FlightTracker(
        localizer.manifest.gsd_m, track=track, max_speed_mps=max_speed,
        prior=SearchDisc(search.latitude, search.longitude, search.radius_m) if search else None,
    )  # fmt: skip
    stream = follow_folder(follow, idle_timeout_s=follow_timeout) if follow is not None else paths
    if follow is not None:
        progress = False  # one line per photo instead
    done_paths = []
    results = []
    missing_truth = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(paths), unit="photo", desc="localizing")
    try:
        for path in stream:
            t = capture_seconds(path) if track else None
            result = localize_file(localizer, path, heading_offset_deg=heading_offset,
                                   prior=prior_disc(tracker, t, search) if track else search)
            tracker.process(result, t)
            done_paths.append(path)
            meta_truth = None
            lat, lon = result.extra.get("exif_latitude"), result.extra.get("exif_longitude")
            if lat is not None and lon is not None:
                meta_truth = Truth(lat, lon)
            t = truth_for(path.name, truth_table, None if truth else meta_truth)
            if truth and t is None:
                missing_truth.append(path.name)
            score(result, t)
            if result.status == "no_fix:unreadable_image":
                typer.echo(f"warning: {result.message}", err=True)
            results.append(result)
            write_results_csv(out, results, fmt, corrected=bool(heading_offset))
            if follow is not None:
                typer.echo(photo_line(result))
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"{path.name}: {result.status}")
    except KeyboardInterrupt:
        if follow is None:
            raise
        typer.echo("stopped following (Ctrl-C)", err=True)
    finally:
        if bar is not None:
            bar.close()
        if results:
            write_results_csv(out, results, fmt, corrected=bool(heading_offset))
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
