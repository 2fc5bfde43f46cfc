"""``wildnav forecast``: where on a map will localization work? A grid of simulated views, localized."""

from __future__ import annotations

from pathlib import Path

import typer

from wildnav.cli.app import app
from wildnav.clikit import cli_errors


@app.command()
@cli_errors
def forecast(
    map_dir: Path = typer.Option(..., "--map", help="Map folder (made by `tilegen build` with feature caches)."),
    out: Path = typer.Option(..., "--out", help="Output GeoTIFF (bands fix_rate, error_m, confidence)."),
    spacing: float = typer.Option(50.0, "--spacing", help="Grid spacing in metres."),
    altitude: float = typer.Option(120.0, "--altitude", help="Flight height above the ground (m)."),
    photometric: str = typer.Option("strong", "--photometric", help="Appearance change: none, mild or strong."),
    camera: str = typer.Option("h20t", "--camera", help="Camera preset (h20t, mavic3, phantom4)."),
    width: int = typer.Option(1024, "--width", help="Simulated photo width in px."),
    extractor: str | None = typer.Option(None, "--extractor", help="Feature configuration (default: the map's)."),
    max_points: int = typer.Option(400, "--max-points", help="At most this many grid points (spacing grows)."),
    time_limit: float | None = typer.Option(None, "--time-limit", help="Stop after this many seconds."),
    seed: int = typer.Option(0, "--seed", help="Random seed of headings, tilts and photometric changes."),
) -> None:
    """Forecast localizability over a map: GeoTIFF + PNG heat map of fix rate and error, per-tile CSV."""
    from wildnav.forecast import run_forecast


    rep = run_forecast(
        map_dir, out, spacing_m=spacing, altitude_m=altitude, photometric=photometric, camera=camera, width=width,
        extractor=extractor, max_points=max_points, time_limit_s=time_limit, seed=seed, progress=True,
    )
    for note in rep.notes:
        typer.echo(f"note: {note}", err=True)
    ev = rep.evaluated
    errs = sorted(p.error_m for p in ev if p.error_m is not None)
    med = f"{errs[len(errs) // 2]:.1f} m" if errs else "n/a"
    typer.echo(f"forecast: {len(ev)} views on a {rep.grid_shape[0]}x{rep.grid_shape[1]} grid ({rep.spacing_m:.0f} m), "
               f"fix rate {rep.fix_rate * 100:.0f}%, median error {med}")
    typer.echo(f"time: {rep.total_s:.1f} s total, {rep.seconds_per_point:.2f} s per grid point")
    typer.echo(f"wrote {rep.tif}, {rep.png}, {rep.tiles_csv}, {rep.points_csv}")
