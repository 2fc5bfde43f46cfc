"""``tilegen refresh``: a new dated imagery layer of a map from a flight's fixed photos (:mod:`tilegen.refresh`)."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from tilegen.cli.app import app
from tilegen.refresh import RefreshConfig, refresh_map
from wildnav.clikit import cli_errors

_DEFAULTS = RefreshConfig()


@app.command()
@cli_errors
def refresh(
    map_dir: Path = typer.Argument(..., help="Map folder (holds map.json) to refresh; its original tiles and caches "
                                   "are never changed."),
    photos: list[Path] = typer.Option(..., "--photos", help="The flight's photos: a folder or files (repeatable)."),
    results: Path = typer.Option(..., "--results", help="The results.csv `wildnav run` wrote for these photos (its "
                                 "homography column)."),
    layer: str | None = typer.Option(None, "--layer", help="Name of the new layer (default: the flight's capture "
                                     "date, YYYY-MM-DD, with -2, -3 ... for another flight that day)."),
    min_confidence: float = typer.Option(_DEFAULTS.min_confidence, "--min-confidence", help="Fixes below this "
                                         "calibrated confidence stay out of the map (wildnav run's bar is 0.5)."),
    max_sigma: float = typer.Option(_DEFAULTS.max_sigma_m, "--max-sigma", help="Fixes whose 1-sigma (sigma_m) is "
                                    "above this many metres stay out (a layer is as well placed as its fixes)."),
    min_inliers: int = typer.Option(_DEFAULTS.min_inliers, "--min-inliers", help="Fixes with fewer homography "
                                    "inliers stay out."),
    max_speed: float = typer.Option(_DEFAULTS.max_speed_mps, "--max-speed", help="Ground speed in m/s a fix must be "
                                    "reachable at from most of its neighbours along the flight (capture times)."),
    max_accel: float = typer.Option(_DEFAULTS.max_accel_mps2, "--max-accel", help="Acceleration in m/s^2 a fix may "
                                    "depart by from the path its neighbours predict."),
    neighbours: int = typer.Option(_DEFAULTS.neighbours, "--neighbours", help="Fixes before and after each photo "
                                   "it is checked against."),
    extractor: list[str] = typer.Option([], "--extractor", "-e", help="Extractor confs to cache on the layer (with "
                                        "their pyramid levels; default: every conf the map has caches of)."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda, for the layer's features."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar (tiles)."),
) -> None:
    """Project every fix above the bars into the map grid through its homography and write the tiles it covers as a
    new dated imagery layer (layers/NAME/: tiles, feature caches, index), beside the original imagery; map.json
    records the layer and its provenance (format version 2). A fix that disagrees with its homography or with its
    neighbours along the flight is refused. Resumable: re-run the same command after an interruption.
    """
    cfg = RefreshConfig(min_confidence=min_confidence, max_sigma_m=max_sigma, min_inliers=min_inliers,
                        max_speed_mps=max_speed, max_accel_mps2=max_accel, neighbours=neighbours)  # fmt: skip
    report = refresh_map(map_dir, photos, results, config=cfg, layer=layer, extractors=extractor or None,
                         device=device, progress=progress and sys.stderr.isatty())  # fmt: skip
    for line in report.lines():
        typer.echo(line)
