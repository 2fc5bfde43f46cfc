"""``wildnav simulate``: render a drone flight (JPEG + DJI EXIF/XMP + truth.csv) from a raster or map folder."""

from __future__ import annotations

from pathlib import Path

import typer

from wildnav.cli.app import app
from wildnav.clikit import cli_errors
from wildnav.errors import InvalidInputError


@app.command()
@cli_errors
def simulate(
    raster: Path | None = typer.Option(None, "--raster", help="Georeferenced RGB raster (GeoTIFF) to fly over."),
    map_dir: Path | None = typer.Option(None, "--map", help="A map folder (maps/NAME) to fly over, from its tiles."),
    out: Path = typer.Option(..., "--out", help="Output folder for DJI_0001.JPG ... and truth.csv."),
    path: str = typer.Option("lawnmower", "--path", help="lawnmower, random, or a GeoJSON file (LineString/Points)."),
    count: int = typer.Option(15, "--count", min=1, help="Number of photos."),
    altitude: float = typer.Option(120.0, "--altitude", help="Height above the ground (m)."),
    camera: str = typer.Option("h20t", "--camera", help="Camera preset: h20t, h20t-small, mavic3, phantom4."),
    width: int = typer.Option(1024, "--width", help="Photo width in px (aspect and field of view kept); 0 = native."),
    heading_noise: float = typer.Option(5.0, "--heading-noise", help="Compass error sd (deg) in the recorded yaw."),
    heading_bias: float = typer.Option(0.0, "--heading-bias", help="Constant compass bias (deg) in the recorded yaw."),
    tilt_noise: float = typer.Option(2.5, "--tilt-noise", help="True camera tilt from nadir, sd (deg)."),
    record_tilt: bool = typer.Option(False, "--record-tilt", help="Write the true tilt in the XMP (else -90/0)."),
    photometric: str = typer.Option("mild", "--photometric", help="Appearance change: none, mild or strong."),
    gps: bool = typer.Option(False, "--gps/--no-gps", help="Write the true position as EXIF GPS and XMP."),
    seed: int = typer.Option(0, "--seed", help="Random seed (same seed -> same bytes)."),
    season: str | None = typer.Option(None, "--season", help="summer, autumn, winter or spring: a procedural world "
                                      "(wildnav demo's world.tif) is rendered in that season (snow, leaf-off trees, "
                                      "ripe or ploughed fields); other rasters get a colour shift only."),
    sun_elevation: float | None = typer.Option(None, "--sun-elevation", help="Sun elevation (deg, 5-90): shadow "
                                               "length of trees and buildings (procedural world; default 45)."),
    sun_azimuth: float | None = typer.Option(None, "--sun-azimuth", help="Sun azimuth (deg clockwise from north): "
                                             "shadows fall opposite (procedural world; default 323, north-west)."),
    route: Path | None = typer.Option(None, "--route", help="Fly a `wildnav plan` route.geojson: photos every "
                                      "--speed x --interval metres along it (instead of --path and --count)."),
    route_name: str = typer.Option("planned", "--route-name", help="With --route: planned or straight."),
    speed: float = typer.Option(10.0, "--speed", help="With --route: ground speed (m/s)."),
    interval: float = typer.Option(2.0, "--interval", help="With --route: seconds between photos."),
    change: float = typer.Option(0.0, "--change", help="Share of the area changed (0-0.5): felled stands, new "
                                 "buildings, a re-routed track (procedural world); truth.csv says how much of "
                                 "each photo changed."),
) -> None:
    """Simulate a drone flight: pinhole photos over flat ground with DJI metadata and the true poses."""
    from wildnav.simulate import TRUTH_NAME, simulate_flight
    from wildnav.world.state import WorldState


    if (raster is None) == (map_dir is None):
        raise InvalidInputError("give exactly one of --raster SOURCE.tif or --map maps/NAME")
    state = None
    if season is not None or sun_elevation is not None or sun_azimuth is not None or change:
        d = WorldState()
        state = WorldState(season=season or d.season,
                           sun_elevation_deg=d.sun_elevation_deg if sun_elevation is None else sun_elevation,
                           sun_azimuth_deg=d.sun_azimuth_deg if sun_azimuth is None else sun_azimuth % 360.0,
                           change=change)  # fmt: skip
    waypoints = None
    if route is not None:
        from wildnav.simulate import GeoSource
        from wildnav.simulate.paths import route_waypoints

        with GeoSource(raster or map_dir) as src:
            waypoints = route_waypoints(src, route, route_name, speed * interval)
    photos = simulate_flight(
        raster or map_dir, out, path=path, count=count, altitude_m=altitude, camera=camera, width=width or None,
        heading_noise_deg=heading_noise, heading_bias_deg=heading_bias, tilt_noise_deg=tilt_noise,
        photometric=photometric, seed=seed, gps=gps, record_tilt=record_tilt, progress=True, state=state,
        waypoints=waypoints, **({"interval_s": interval} if route is not None else {}),
    )
    gsd = photos[0].gsd_m if photos else float("nan")
    typer.echo(f"wrote {len(photos)} photos ({gsd:.3f} m/px at nadir) and {out / TRUTH_NAME}")
