"""``tilegen info``, ``tilegen verify``, ``tilegen preview`` and ``tilegen providers``."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

from tilegen.cli.app import app
from tilegen.inspect import map_summary, verify_map
from tilegen.preview import render_preview
from tilegen.providers import load_providers, user_config_path
from tilegen.verify import verify_bundle
from wildnav.clikit import cli_errors
from wildnav.features.density import keypoint_density_png
from wildnav.mapformat import BUNDLE_MANIFEST, SUMS_NAME, load_map


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


@app.command()
@cli_errors
def info(
    map_dir: Path = typer.Argument(..., help="Map folder (holds map.json)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Summarise a map: area, tiles, GSD, sources, completeness, feature caches."""
    s = map_summary(map_dir)
    if as_json:
        typer.echo(json.dumps(s, indent=2))
        return
    rows, cols = s["grid"]
    w, h = s["tile_size_px"]
    typer.echo(f"map        {s['map']} ({s['format']}, {s['tool_version']}, updated {s['updated']})")
    typer.echo(f"area       {s['area_km2']:.3f} km² bbox {', '.join(f'{v:.6f}' for v in s['bbox'])}")
    typer.echo(f"crs        {s['crs'] if len(s['crs']) < 40 else s['crs_name']} ({s['crs_name']})")
    zoom = f" (from XYZ zoom {s['zoom']})" if s["zoom"] is not None else ""
    typer.echo(f"gsd        {s['gsd_m']} m/px{zoom}")
    typer.echo(f"tiles      {s['tiles']} of {w}x{h} px, overlap {s['overlap']}, grid {rows}x{cols}, "
               f"{s['empty_cells']} empty cells, mean valid {s['valid_fraction_mean']:.1%}")  # fmt: skip
    state = "complete" if s["complete"] else f"INCOMPLETE, {s['missing']} tile(s) missing (re-run the build)"
    typer.echo(f"status     {state}")
    for src in s["sources"]:
        typer.echo(f"source     {src.get('source')} [{src.get('kind')}] "
                   f"attribution: {src.get('attribution') or '-'}; licence: {src.get('licence') or '-'}")  # fmt: skip
    if s["features"]:
        for conf, f in s["features"].items():
            km = f" mean {f['keypoints_mean']} keypoints" if f.get("keypoints_mean") is not None else ""
            typer.echo(f"features   {conf}: {f['tiles_cached']}/{f['tiles_total']} tiles cached{km}")
    else:
        typer.echo(f"features   none (compute with: tilegen features --map {map_dir} --extractor aliked)")
    for lay in s["layers"]:
        typer.echo(f"layer      {lay['name']}: {lay['tiles']} tile(s) refreshed from {lay['photos_used']} photo(s) "
                   f"captured {lay['captured']} ({lay['photos_refused']} refused; {lay['results']})")
    if s["stale"]:
        typer.echo(f"stale      {'tile':<12} {'stale':>6} {'covered':>8}  newest layer (share of the tile where the "
                   "fixed photos disagree with the original imagery)")
        for tid, q in s["stale"].items():
            typer.echo(f"           {tid:<12} {q['stale']:>6.2f} {q['coverage']:>7.0%}  {q['layer']}")
    elif s["format"].endswith("v1"):
        typer.echo("stale      unknown (no refresh yet: tilegen refresh MAP --photos DIR --results CSV)")
    typer.echo(f"disk       {_mb(s['disk_bytes'])}")


@app.command()
@cli_errors
def verify(
    map_dir: Path = typer.Argument(..., help="Map folder (holds map.json), bundle file (NAME.wnav) or unpacked "
                                   "bundle folder."),
    no_caches: bool = typer.Option(False, "--no-caches", help="Skip the feature-cache checks."),
    as_json: bool = typer.Option(False, "--json", help="Print the problems as JSON."),
) -> None:
    """Re-check every tile's checksum and georeferencing (and the feature caches); exit 1 on any fault.

    A bundle (file or unpacked folder): every member against SHA256SUMS, nothing missing or extra, the caches
    and index it holds; the faulty member is named.
    """

    if map_dir.is_file() or (map_dir / SUMS_NAME).is_file() or (map_dir / BUNDLE_MANIFEST).is_file():
        info, bproblems = verify_bundle(map_dir, check_caches=not no_caches)
        _report(bproblems, as_json, lambda p: f"{p.kind:<12} {p.member:<30} {p.message}",
                f"error: {map_dir}: {len(bproblems)} problem(s); first: member "
                f"{bproblems[0].member if bproblems else ''}")  # fmt: skip
        if not as_json and info is not None:
            typer.echo(f"{map_dir}: OK, bundle of {info.tile_count} tiles, {info.members} members verified")
        return
    m, problems = verify_map(map_dir, check_caches=not no_caches)
    _report(problems, as_json, lambda p: f"{p.kind:<12} {p.tile:<12} {p.message}",
            f"error: {map_dir}: {len(problems)} problem(s) in {len(m.tiles)} tiles")  # fmt: skip
    if not as_json:
        typer.echo(f"{map_dir}: OK, {len(m.tiles)} tiles verified")


def _report(problems: list[Any], as_json: bool, line: Callable[[Any], str], error: str) -> None:
    """Print ``problems`` (one ``line`` each, or JSON); with any, ``error`` on stderr and exit 1."""
    if as_json:
        typer.echo(json.dumps([p.__dict__ for p in problems], indent=2))
    else:
        for p in problems:
            typer.echo(line(p))
    if problems:
        typer.echo(error, err=True)
        raise typer.Exit(1)


@app.command()
@cli_errors
def preview(
    map_dir: Path = typer.Argument(..., help="Map folder (holds map.json)."),
    out: Path | None = typer.Option(None, "--out", "-o", help="PNG to write (default MAP/preview.png)."),
    size: int = typer.Option(2000, "--size", help="Longest side of the PNG in pixels."),
    labels: bool = typer.Option(True, "--labels/--no-labels", help="Write tile ids on the outlines."),
    density: str | None = typer.Option(None, "--density", help="Also write a keypoint-density overview of this "
                                       "extractor's caches (e.g. aliked) as density_<name>.png beside the PNG."),
) -> None:
    """Write a PNG overview of the map with tile outlines (missing tiles in red)."""
    path = render_preview(map_dir, out, max_px=size, labels=labels)
    typer.echo(str(path))
    if density:

        typer.echo(str(keypoint_density_png(*load_map(map_dir), density, path.with_name(f"density_{density}.png"))))


@app.command()
@cli_errors
def providers(
    config: Path | None = typer.Option(None, "--providers", help="Provider registry JSON file."),
    as_json: bool = typer.Option(False, "--json", help="Print the registry as JSON."),
) -> None:
    """List the imagery providers tilegen knows (built-in plus the user's file) and their terms."""
    reg = load_providers(config)
    if as_json:
        typer.echo(json.dumps({k: p.to_json() for k, p in reg.items()}, indent=2))
        return
    typer.echo(f"user file: {config or user_config_path()}")
    for p in reg.values():
        ok = "offline copies allowed" if p.offline_allowed else "REFUSED: terms forbid bulk/offline copies"
        typer.echo(f"{p.name:<20} max zoom {p.max_zoom:<3} {ok}; {p.attribution or '-'} ({p.licence or '-'})")
