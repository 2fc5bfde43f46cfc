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
    map_dir: Path = typer.Option(..., "--map", help="Map folder (made by `tilegen build`)."),
    photos: list[Path] = typer.Option(
        ..., "--photos", help="Photo files or folders (JPEG/MPO, PNG, TIFF): --photos A B C or repeated."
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
) -> None:
    """Localize drone photos against a map's cached features; write one CSV row per photo and a summary."""
    from wildnav.localize import Localizer, Prior, localize_file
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
    paths = order_by_capture_time(find_photos([*photos, *(Path(a) for a in extra)]))
    if not paths:
        raise InvalidInputError("no photos found (JPEG, MPO, PNG or TIFF files or folders of them)")
    if threads is not None:
        from wildnav.features import configure_threads

        configure_threads(threads)
    localizer = Localizer(map_dir, extractor, device, min_confidence=min_confidence, top_k=top_k)
    typer.echo(
        f"map {localizer.manifest.name}: {len(localizer.tiles)} tiles ({extractor} caches loaded in "
        f"{localizer.load_time_s:.2f} s); {len(paths)} photos",
        err=True,
    )
    results = []
    missing_truth = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(paths), unit="photo", desc="localizing")
    try:
        for path in paths:
            result = localize_file(localizer, path, heading_offset_deg=heading_offset, prior=search)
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
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"{path.name}: {result.status}")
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

        written = make_plots(plots, results, localizer, paths)
        typer.echo(f"wrote {len(written)} figure(s) to {plots}", err=True)
    for line in summarize(results).lines():
        typer.echo(line)
    typer.echo(f"results: {out}")
