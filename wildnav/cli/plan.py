"""``wildnav plan``: a transit from A to B through ground the drone can localize on (wildnav.plan)."""

from __future__ import annotations

from pathlib import Path

import typer

from wildnav.cli.app import app
from wildnav.clikit import cli_errors
from wildnav.errors import InvalidInputError


def _latlon(text: str, what: str) -> tuple[float, float]:
    try:
        lat, lon = (float(v) for v in text.split(","))
    except ValueError:
        raise InvalidInputError(f"--{what} must be LAT,LON (degrees), got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise InvalidInputError(f"--{what} {text}: latitude or longitude out of range")
    return lat, lon


@app.command()
@cli_errors
def plan(
    map_dir: Path = typer.Option(..., "--map", help="The map folder (or bundle) the drone will fly on."),
    start: str | None = typer.Option(None, "--from", help="A transit: start LAT,LON (degrees), with --to."),
    goal: str | None = typer.Option(None, "--to", help="A transit: goal LAT,LON (degrees)."),
    area: Path | None = typer.Option(None, "--area", help="A survey: a GeoJSON polygon covered by lawn-mower lines "
                                     "(their direction chosen for localizability), instead of --from/--to."),
    spacing: float = typer.Option(100.0, "--spacing", help="With --area: metres between the survey lines."),
    out: Path = typer.Option(..., "--out", help="Output folder: route.plan, route.waypoints, route.geojson, "
                             "route.png."),
    forecast: Path | None = typer.Option(None, "--forecast", help="The map's forecast GeoTIFF (`wildnav "
                                         "forecast`); default: run it now into OUT/forecast.tif."),
    altitude: float = typer.Option(120.0, "--altitude", help="Flight height above the ground (m)."),
    speed: float = typer.Option(10.0, "--speed", help="Ground speed (m/s)."),
    interval: float = typer.Option(2.0, "--interval", help="Seconds between photos."),
    max_gap: float = typer.Option(20.0, "--max-gap-s", help="Longest time allowed between expected fixes (s): "
                                  "what the vehicle's dead reckoning and its EKF's GPS timeout allow."),
    keep_out: Path | None = typer.Option(None, "--keep-out", help="GeoJSON of polygons the route must avoid."),
) -> None:
    """Plan a transit or a survey whose expected fixes are never further apart than --max-gap-s; exit 1 if none
    is."""
    from wildnav.plan import (
        Forecast,
        plan_survey,
        plan_survey_direction,
        plan_transit,
        plot_route,
        read_area,
        read_keep_out,
        write_qgc_plan,
        write_route_geojson,
        write_waypoints,
    )

    transit = start is not None and goal is not None
    if (area is not None and (start is not None or goal is not None)) or (area is None and not transit):
        raise InvalidInputError("give either --from and --to (a transit) or --area (a survey)")
    a, b = (_latlon(start, "from"), _latlon(goal, "to")) if area is None else (None, None)
    area_ll = read_area(area) if area is not None else None
    out.mkdir(parents=True, exist_ok=True)
    if forecast is None:
        from wildnav.forecast import run_forecast

        forecast = out / "forecast.tif"
        typer.echo(f"no --forecast: running wildnav forecast --map {map_dir} --out {forecast}", err=True)
        run_forecast(map_dir, forecast, altitude_m=altitude, progress=True)
    fc = Forecast.read(forecast)
    rings_xy, rings_ll = read_keep_out(keep_out, fc.crs) if keep_out else (None, None)
    if area_ll is not None:
        route, table = plan_survey(fc, area_ll, spacing_m=spacing, speed_mps=speed, interval_s=interval,
                                   max_gap_s=max_gap, keep_out=rings_xy)  # fmt: skip
        other = plan_survey_direction(fc, area_ll, 0.0, spacing, speed, interval, max_gap, rings_xy)
        name_other = "north-south lines"
        typer.echo(f"survey: lines at {route.weight:.0f} deg from north chosen of {len(table)} directions")
    else:
        assert a is not None and b is not None
        route, other = plan_transit(fc, a, b, speed_mps=speed, interval_s=interval, max_gap_s=max_gap,
                                    keep_out=rings_xy)  # fmt: skip
        name_other = "straight"
    write_qgc_plan(out / "route.plan", route, altitude_m=altitude, speed_mps=speed, keep_out=rings_ll)
    write_waypoints(out / "route.waypoints", route, altitude_m=altitude)
    write_route_geojson(out / "route.geojson", route, other, name_other)
    plot_route(out / "route.png", fc, route, other, max_gap, name_other)
    typer.echo("| route | length | photos | expected fixes | worst gap | localizable | P(gap > max) |")
    typer.echo("|---|---|---|---|---|---|---|")
    for name, r in (("planned", route.report), (name_other, other.report)):
        typer.echo(f"| {name} | {r.length_m:.0f} m | {r.photos} | {r.expected_fixes:.1f} | {r.worst_gap_s:.0f} s "
                   f"({r.worst_gap_m:.0f} m) | {100 * r.localizable_share:.0f} % | {r.p_gap_exceeds:.2f} |")
    typer.echo(f"wrote {out / 'route.plan'}, route.waypoints, route.geojson, route.png")
    if not route.report.meets_gap:
        (la0, lo0), (la1, lo1) = route.report.worst_gap_at or ((0.0, 0.0), (0.0, 0.0))
        typer.echo(f"error: no route keeps the gaps under {max_gap:g} s; the best one written has a "
                   f"{route.report.worst_gap_s:.0f} s gap from {la0:.6f},{lo0:.6f} to {la1:.6f},{lo1:.6f}", err=True)
        raise typer.Exit(1)
