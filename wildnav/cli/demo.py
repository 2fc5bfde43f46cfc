"""``wildnav demo``: the whole pipeline offline: synthetic world -> map with feature caches -> flight -> fixes."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import typer

from wildnav.cli.app import app
from wildnav.clikit import cli_errors
from wildnav.errors import CacheMismatchError, InvalidInputError, MapMismatchError

log = logging.getLogger(__name__)

MAP_NAME = "synthetic-finland"


@dataclass
class DemoReport:
    """Where the demo wrote things and how long each step took."""

    out: Path
    world: Path
    map_dir: Path
    flight_dir: Path
    results_csv: Path
    geojson: Path
    plots_dir: Path | None
    tiles: int
    photos: int
    summary_lines: list[str]
    timings_s: dict[str, float] = field(default_factory=dict)
    results: list[Any] = field(default_factory=list)


def _parse_size(text: str, what: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().replace("x", ",").split(","))
    except ValueError as exc:
        raise InvalidInputError(f"{what} must be WIDTHxHEIGHT in pixels, got {text!r}") from exc
    if w < 64 or h < 64:
        raise InvalidInputError(f"{what} must be at least 64x64 px, got {text!r}")
    return w, h


def _world_is_current(path: Path, stamp: dict[str, Any]) -> bool:
    side = path.with_suffix(".json")
    try:
        return path.is_file() and json.loads(side.read_text()) == stamp
    except (OSError, ValueError):
        return False


def run_demo(
    out: Path,
    *,
    world_size: tuple[int, int] = (4500, 3000),
    tile_size: tuple[int, int] = (1400, 1200),
    count: int = 15,
    altitude_m: float = 120.0,
    width: int = 1024,
    extractor: str = "aliked",
    photometric: str = "mild",
    heading_noise_deg: float = 5.0,
    seed: int = 0,
    plots: bool = True,
    progress: bool = True,
    echo: Callable[[str], None] = lambda s: None,
) -> DemoReport:
    """Run the four demo steps into ``out``; a re-run reuses the world and resumes the map build."""
    # the pipeline's modules here, not at import: `wildnav --help` and `wildnav run` start without them
    from tilegen.build import build_map
    from wildnav.localize import localize_file, single_localizer
    from wildnav.photos import order_by_capture_time
    from wildnav.plots import make_plots
    from wildnav.results import read_truth, score, summarize, truth_for, write_geojson, write_results_csv
    from wildnav.simulate import TRUTH_NAME, simulate_flight
    from wildnav.world import DEFAULT_CRS, generate_world

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}

    # 1. world
    t0 = time.perf_counter()
    world = out / "world.tif"
    stamp = {"size_px": list(world_size), "seed": seed, "gsd_m": 0.15, "crs": DEFAULT_CRS, "version": 1}
    if _world_is_current(world, stamp):
        echo(f"[1/4] world: reusing {world}")
    else:
        echo(f"[1/4] world: generating a {world_size[0]}x{world_size[1]} px synthetic area at 0.15 m/px ...")
        generate_world(world, size_px=world_size, seed=seed, progress=progress)
        world.with_suffix(".json").write_text(json.dumps(stamp))
    timings["world"] = time.perf_counter() - t0

    # 2. map with feature caches
    t0 = time.perf_counter()
    map_dir = out / "maps" / MAP_NAME
    echo(f"[2/4] map: tilegen build {world.name} -> {map_dir} ({tile_size[0]}x{tile_size[1]} tiles, "
         f"{extractor} caches) ...")
    def build(overwrite: bool) -> Any:
        return build_map([str(world)], map_dir, crs=DEFAULT_CRS, gsd=0.15, tile_size=tile_size, features=extractor,
                         offline=True, progress=progress, resume=not overwrite, overwrite=overwrite)

    try:
        report = build(False)
    except MapMismatchError as exc:  # the demo owns its folder: a map from other settings is rebuilt
        echo(f"      {exc}; rebuilding it")
        report = build(True)
    timings["map"] = time.perf_counter() - t0

    # 3. flight
    t0 = time.perf_counter()
    flight = out / "flight"
    echo(f"[3/4] flight: simulating {count} photos from {altitude_m:g} m ({photometric} photometric change) ...")
    simulate_flight(world, flight, count=count, altitude_m=altitude_m, width=width, photometric=photometric,
                    heading_noise_deg=heading_noise_deg, seed=seed, progress=progress)
    timings["flight"] = time.perf_counter() - t0

    # 4. localize (the `wildnav run` code path, with truth)
    t0 = time.perf_counter()
    echo("[4/4] localize: wildnav run against the map's cached features ...")
    try:
        localizer = single_localizer(map_dir, extractor)
    except CacheMismatchError as exc:  # caches from an older extractor configuration
        echo(f"      {exc}; rebuilding the map")
        t1 = time.perf_counter()
        report = build(True)
        timings["map"] += time.perf_counter() - t1
        localizer = single_localizer(map_dir, extractor)
    truth = read_truth(flight / TRUTH_NAME)
    paths = order_by_capture_time(sorted(flight.glob("DJI_*.JPG")))
    results = []
    it: Any = paths
    if progress:
        from tqdm import tqdm

        it = tqdm(paths, unit="photo", desc="localizing")
    results_csv = out / "results.csv"
    for p in it:
        r = localize_file(localizer, p)
        score(r, truth_for(p.name, truth))
        results.append(r)
        write_results_csv(results_csv, results)
    geo = write_geojson(out / "results.geojson", results)
    timings["localize"] = time.perf_counter() - t0
    plots_dir = None
    if plots:

        t0 = time.perf_counter()
        plots_dir = out / "plots"
        make_plots(plots_dir, results, localizer, paths)
        timings["plots"] = time.perf_counter() - t0
    return DemoReport(out, world, map_dir, flight, results_csv, geo, plots_dir, report.tiles_written +
                      report.tiles_skipped, len(paths), summarize(results).lines(), timings, results)


@app.command()
@cli_errors
def demo(
    out: Path = typer.Option(Path("demo"), "--out", help="Folder for the world, map, flight, results and plots."),
    world_size: str = typer.Option("4500x3000", "--world-size", help="Synthetic world size in px (0.15 m/px)."),
    tile_size: str = typer.Option("1400x1200", "--tile-size", help="Map tile size in px."),
    count: int = typer.Option(15, "--count", min=1, help="Photos in the simulated flight."),
    altitude: float = typer.Option(120.0, "--altitude", help="Flight height above the ground (m)."),
    width: int = typer.Option(1024, "--width", help="Photo width in px (DJI H20T wide camera, 4:3)."),
    extractor: str = typer.Option("aliked", "--extractor", help="Feature configuration for the caches."),
    photometric: str = typer.Option("mild", "--photometric", help="none, mild or strong."),
    seed: int = typer.Option(0, "--seed", help="Seed of the world and the flight."),
    plots: bool = typer.Option(True, "--plots/--no-plots", help="Write the track/error figures."),
    threads: int | None = typer.Option(None, "--threads", help="CPU threads for torch/OpenCV."),
) -> None:
    """Offline demo: generate a synthetic area, build its map, simulate a flight and localize it."""
    if threads is not None:
        from wildnav.features import configure_threads

        configure_threads(threads)
    t0 = time.perf_counter()
    rep = run_demo(
        out, world_size=_parse_size(world_size, "--world-size"), tile_size=_parse_size(tile_size, "--tile-size"),
        count=count, altitude_m=altitude, width=width, extractor=extractor, photometric=photometric, seed=seed,
        plots=plots, progress=True, echo=lambda s: typer.echo(s, err=True),
    )
    total = time.perf_counter() - t0
    typer.echo("")
    typer.echo(f"wildnav demo: {rep.photos} simulated photos over a {rep.tiles}-tile map")
    for line in rep.summary_lines:
        typer.echo("  " + line)
    typer.echo("timings: " + "   ".join(f"{k} {v:.1f} s" for k, v in rep.timings_s.items()) + f"   total {total:.1f} s")
    typer.echo(f"world:    {rep.world}")
    typer.echo(f"map:      {rep.map_dir}")
    typer.echo(f"photos:   {rep.flight_dir} (truth: {rep.flight_dir / 'truth.csv'})")
    typer.echo(f"results:  {rep.results_csv}  {rep.geojson}")
    if rep.plots_dir is not None:
        typer.echo(f"plots:    {rep.plots_dir}")
    typer.echo(f"again by hand: wildnav run --map {rep.map_dir} --photos {rep.flight_dir} --truth "
               f"{rep.flight_dir / 'truth.csv'} --out {rep.out / 'results.csv'} --plots {rep.out / 'plots'}")
