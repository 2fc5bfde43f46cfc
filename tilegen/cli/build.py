"""``tilegen build``: build (or resume) a map folder."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import typer

from tilegen.build import DEFAULT_MAX_SOURCE_TILES, build_map, plan_build
from tilegen.cli.app import app
from tilegen.cli.index import build_map_index
from wildnav.clikit import cli_errors
from wildnav.errors import InvalidInputError
from wildnav.features.pyramid import parse_altitude_range
from wildnav.geo import parse_bbox

EXIT_INCOMPLETE = 2


def parse_tile_size(text: str) -> tuple[int, int]:
    """``"1400x1200"`` -> (1400, 1200)."""
    parts = text.lower().replace("*", "x").split("x")
    try:
        width, height = (int(p) for p in parts)
    except ValueError:
        raise InvalidInputError(f"--tile-size must be WIDTHxHEIGHT in pixels, got {text!r}") from None
    return width, height


def _placeholders(values: list[str]) -> tuple[str, ...]:
    import hashlib

    out = []
    for v in values:
        p = Path(v).expanduser()
        if p.is_file():
            out.append(hashlib.sha256(p.read_bytes()).hexdigest())
        elif len(v) == 64 and all(c in "0123456789abcdef" for c in v.lower()):
            out.append(v.lower())
        else:
            raise InvalidInputError(f"--placeholder {v!r} is neither an image file nor a sha256")
    return tuple(out)


def _human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


@app.command()
@cli_errors
def build(
    source: list[str] = typer.Option(..., "--source", "-s", help="Raster file, folder, glob, XYZ/WMTS URL template "
                                     "({z}/{x}/{y}, {-y}), 'wms:' GetMap URL, or provider name. Repeatable: earlier "
                                     "sources win, later ones fill their gaps."),
    out: Path = typer.Option(..., "--out", "-o", help="Map folder to write, e.g. maps/NAME."),
    bbox: str | None = typer.Option(None, "--bbox", help="W,S,E,N in WGS84 degrees (default: union of the rasters)."),
    gsd: float | None = typer.Option(None, "--gsd", help="Output ground sample distance in metres/pixel "
                                     "(default: the source's native resolution)."),
    zoom: int | None = typer.Option(None, "--zoom", help="XYZ zoom to fetch (default: from --gsd)."),
    tile_size: str = typer.Option("1400x1200", "--tile-size", help="Output tile size WIDTHxHEIGHT in pixels."),
    overlap: float = typer.Option(0.25, "--overlap", help="Fraction of a tile shared by adjacent tiles, in [0, 1)."),
    crs: str | None = typer.Option(None, "--crs", help="Output projected CRS (default: UTM zone of the bbox centre)."),
    features: str = typer.Option("none", "--features", help="Feature caches: aliked|disk|superpoint|sift|none."),
    altitude: str | None = typer.Option(None, "--altitude", help="Heights above ground (m) of the flights the map is "
                                        "for, LOW-HIGH or one value (default 40-150): picks the feature pyramid "
                                        "levels written (docs/features.md \"Feature pyramid\")."),
    camera: str | None = typer.Option(None, "--camera", help="Camera preset of those flights (default mavic3: 4:3, "
                                      "84 deg diagonal; h20t, phantom4, ...)."),
    levels: str | None = typer.Option(None, "--levels", help="Write exactly these pyramid levels of --features "
                                      "(comma list, e.g. aliked,aliked-native) instead of the ones --altitude picks."),
    resume: bool = typer.Option(False, "--resume", help="Complete an interrupted build (a re-run does this too)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a map built with other settings."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print the plan and exit; fetch and write nothing."),
    yes: bool = typer.Option(False, "--yes", "-y", help="Allow a build above --max-source-tiles source tiles."),
    max_source_tiles: int = typer.Option(DEFAULT_MAX_SOURCE_TILES, "--max-source-tiles",
                                         help="Source tiles a build may fetch without --yes."),
    workers: int = typer.Option(os.cpu_count() or 1, "--workers", "-j", help="Worker processes (default: the CPU "
                                "count); with --scheduler local, the LocalCluster's worker count."),
    scheduler: str | None = typer.Option(None, "--scheduler", help="Run the tile tasks on a dask cluster: 'local' "
                                         "(start a LocalCluster) or tcp://HOST:8786. The map folder must be on a "
                                         "filesystem shared with the workers. Needs pip install 'wildnav\\[cluster]'."),
    cluster_write: str = typer.Option("workers", "--cluster-write", help="With --scheduler: 'workers' write tiles "
                                      "into the shared map folder; 'client': workers send the bytes back and this "
                                      "process writes them (no shared map folder needed)."),
    offline: bool = typer.Option(False, "--offline", help="Use only the tile cache; make no HTTP request."),
    max_missing: int = typer.Option(0, "--max-missing", help="Missing tiles tolerated before exiting non-zero."),
    tms: bool = typer.Option(False, "--tms", help="The URL template's {y} counts rows from the south (TMS)."),
    cache_dir: Path | None = typer.Option(None, "--cache-dir", help="Source-tile cache (default ~/.cache/tilegen)."),
    user_agent: str | None = typer.Option(None, "--user-agent", help="HTTP User-Agent (default: tilegen/<version> "
                                          "(+project url)). Identify yourself; never a browser string."),
    max_connections: int | None = typer.Option(None, "--max-connections", help="Concurrent requests per host "
                                               "(default: the provider's, 2)."),
    providers: Path | None = typer.Option(None, "--providers", help="Provider registry JSON file "
                                          "(default $TILEGEN_PROVIDERS or ~/.config/tilegen/providers.json)."),
    placeholder: list[str] = typer.Option([], "--placeholder", help="Known 'no data' tile (image file or sha256), "
                                          "treated as a hole. Repeatable."),
    resampling: str = typer.Option("bilinear", "--resampling", help="nearest|bilinear|cubic."),
    src_nodata: float | None = typer.Option(None, "--src-nodata", help="Treat this raster value (in every band) "
                                            "as nodata, for files that fill their edges without declaring it."),
    timeout: float = typer.Option(20.0, "--timeout", help="HTTP timeout in seconds."),
    retries: int = typer.Option(5, "--retries", help="Retries per source tile (exponential back-off + jitter)."),
    allow_restricted: bool = typer.Option(False, "--allow-restricted", help="Use a registered provider whose public "
                                          "terms forbid offline copies (only with the provider's written permission)."),
    as_json: bool = typer.Option(False, "--json", help="Print the plan / report as JSON."),
) -> None:
    """Build a map folder of georeferenced tiles from a tile server or local orthophotos."""
    kwargs = {
        "bbox": parse_bbox(bbox) if bbox else None,
        "gsd": gsd,
        "zoom": zoom,
        "tile_size": parse_tile_size(tile_size),
        "overlap": overlap,
        "crs": crs,
        "features": features,
        "offline": offline,
        "tms": tms,
        "providers": providers,
        "cache_dir": cache_dir,
        "user_agent": user_agent,
        "resampling": resampling,
        "timeout": timeout,
        "retries": retries,
        "max_connections": max_connections,
        "placeholders": _placeholders(placeholder),
        "allow_restricted": allow_restricted,
        "src_nodata": src_nodata,
        "altitude": parse_altitude_range(altitude) if altitude else None,
        "camera": camera,
        "levels": [v.strip() for v in levels.split(",") if v.strip()] if levels else None,
    }
    quiet = logging.getLogger().getEffectiveLevel() > logging.WARNING
    plan = plan_build(source, out, **kwargs)  # type: ignore[arg-type]
    summary = plan.summary()
    if dry_run or not (as_json or quiet):
        _print_plan(summary, as_json)
    if dry_run:
        if plan.source_tiles > max_source_tiles:
            typer.echo(f"note: above {max_source_tiles} source tiles a real run needs --yes", err=True)
        return
    report = build_map(
        source, out, plan=plan, resume=resume, overwrite=overwrite, workers=workers, max_missing=max_missing,
        progress=not quiet, yes=yes, max_source_tiles=max_source_tiles, offline=offline, scheduler=scheduler,
        cluster_write=cluster_write,
    )  # fmt: skip
    if as_json:
        typer.echo(json.dumps({
            "map_dir": str(report.map_dir), "written": report.tiles_written, "skipped": report.tiles_skipped,
            "empty": report.tiles_empty, "missing": report.missing, "complete": report.complete,
            "fetched": report.fetched, "from_cache": report.from_cache, "seconds": round(report.seconds, 3),
        }, indent=2))  # fmt: skip
    elif not quiet or not report.complete:
        state = "complete" if report.complete else f"INCOMPLETE: {len(report.missing)} tile(s) missing"
        typer.echo(
            f"{report.map_dir}: {report.tiles_written} written, {report.tiles_skipped} already there, "
            f"{report.tiles_empty} empty; {report.fetched} source tiles fetched, {report.from_cache} from cache; "
            f"{state} ({report.seconds:.1f} s)"
        )
    if len(report.missing) > max_missing:
        shown = ", ".join(report.missing[:5]) + (" ..." if len(report.missing) > 5 else "")
        first = next(iter(report.messages.values()), "")
        typer.echo(
            f"error: map incomplete: {len(report.missing)} tile(s) missing ({shown}){'; ' + first if first else ''}; "
            "re-run the same command to resume",
            err=True,
        )
        raise typer.Exit(EXIT_INCOMPLETE)
    if plan.features != "none" and report.complete:  # the global tile index over the caches (issue 6)
        for level in plan.levels:
            typer.echo(build_map_index(out, level, progress=not quiet), err=True)


def _print_plan(s: dict[str, object], as_json: bool) -> None:
    if as_json:
        typer.echo(json.dumps(s, indent=2))
        return
    rows, cols = s["grid"]  # type: ignore[misc]
    w, h = s["tile_size_px"]  # type: ignore[misc]
    bb = ", ".join(f"{v:.6f}" for v in s["bbox"])  # type: ignore[attr-defined]
    typer.echo(f"plan for {s['out']}:")
    typer.echo(f"  bbox       {bb}")
    typer.echo(f"  crs        {s['crs'] if len(str(s['crs'])) < 40 else '(WKT)'}")
    typer.echo(f"  gsd        {s['gsd_m']} m/px" + (f" (zoom {s['zoom']})" if s["zoom"] is not None else ""))
    typer.echo(f"  tiles      {s['output_tiles']} of {w}x{h} px (grid {rows}x{cols}, {s['empty_cells']} empty)")
    typer.echo(f"  source     {s['source_tiles']} tiles to fetch")
    typer.echo(f"  estimate   {_human_bytes(float(s['bytes_estimate']))}")  # type: ignore[arg-type]
    if s["levels"]:
        fl = s["flights"]
        lo, hi = fl["altitude_m"]  # type: ignore[index]
        typer.echo(f"  levels     {', '.join(s['levels'])} (flights at {lo:g}-{hi:g} m, camera {fl['camera']})")  # type: ignore[arg-type,index]
