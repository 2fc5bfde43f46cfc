"""Benchmark: tilegen build throughput serial, with local processes and on a dask LocalCluster; 64-core projection.

    .venv/bin/python bench/bench_cluster.py            # 6x4 tiles without features, 2x2 with aliked; records
    .venv/bin/python bench/bench_cluster.py --quick    # 2x2 tiles, no features (about 30 s); does not record

Every configuration builds the same map from the same synthetic GeoTIFF (a local raster source, so no HTTP
politeness limit is involved) into a fresh folder and checks that all configurations give byte-identical
tiles. The table goes into bench/RESULTS.md, section "cluster" (--no-record: print only). Each process runs its
math on one thread (OMP_NUM_THREADS=1, set before torch loads), so "N processes" means N cores and the scaling
efficiency is a per-core number that can be projected.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy/torch load: one core per process
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
from rasterio.transform import from_origin

TILE = (1400, 1200)
OVERLAP = 0.25
GSD = 0.15


@dataclass
class Row:
    mode: str
    features: str
    tiles: int
    seconds: float
    startup_s: float = 0.0
    cpu_s: float = 0.0  # CPU seconds of every process that took part (this one, pool or cluster workers)

    @property
    def cpu_per_tile(self) -> float:
        return self.cpu_s / self.tiles if self.tiles else float("nan")

    @property
    def tps(self) -> float:
        return self.tiles / self.seconds if self.seconds > 0 else float("nan")


def write_raster(path: Path, cols: int, rows: int) -> Path:
    """A textured RGB GeoTIFF exactly covering ``cols`` x ``rows`` output tiles at 0.15 m in UTM 35N."""
    step_x, step_y = round(TILE[0] * (1 - OVERLAP)), round(TILE[1] * (1 - OVERLAP))
    width, height = TILE[0] + (cols - 1) * step_x, TILE[1] + (rows - 1) * step_y
    rng = np.random.default_rng(3)
    profile = {
        "driver": "GTiff", "width": width, "height": height, "count": 3, "dtype": "uint8",
        "crs": "EPSG:32635", "transform": from_origin(500_000.0, 6_700_000.0, GSD, GSD), "nodata": 0,
        "tiled": True, "blockxsize": 512, "blockysize": 512, "compress": "deflate",
    }  # fmt: skip
    with rasterio.open(path, "w", **profile) as dst:
        for _, window in dst.block_windows(1):
            h, w = window.height, window.width
            yy, xx = np.mgrid[window.row_off : window.row_off + h, window.col_off : window.col_off + w]
            base = 128 + 50 * np.sin(xx / 31.0) * np.cos(yy / 43.0) + 30 * np.sin((xx + yy) / 97.0)
            blobs = rng.normal(0, 1, size=(3, h // 8 + 1, w // 8 + 1)).repeat(8, 1).repeat(8, 2)[:, :h, :w] * 25
            dst.write(np.clip(base[None] + blobs + rng.normal(0, 6, (3, h, w)), 1, 255).astype(np.uint8), window=window)
    return path


def tile_hashes(map_dir: Path) -> dict[str, str]:
    from wildnav.mapformat import MapFolder

    return {t.id: t.sha256 for t in MapFolder(map_dir).load().tiles}


def cpu_seconds(pids: list[int]) -> float:
    """CPU time (user + system) of this process, its reaped children (a finished process pool) and ``pids``."""
    import resource

    import psutil

    total = time.process_time()
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    total += kids.ru_utime + kids.ru_stime
    for pid in pids:
        t = psutil.Process(pid).cpu_times()
        total += t.user + t.system
    return total


def run_build(
    raster: Path, out: Path, features: str, *, workers: int = 1, executor: object = None
) -> tuple[int, float, float]:
    """Build the map; return (tiles written, wall seconds, CPU seconds of all processes taking part)."""
    from tilegen.build import build_map

    kwargs: dict[str, object] = {"tile_size": TILE, "overlap": OVERLAP, "features": features, "workers": workers}
    pids: list[int] = []
    if executor is not None:
        kwargs["executor"] = executor
        pids = list(executor.worker_pids().values())  # type: ignore[attr-defined]
    cpu0 = cpu_seconds(pids)
    t0 = time.perf_counter()
    report = build_map([str(raster)], out, **kwargs)  # type: ignore[arg-type]
    seconds = time.perf_counter() - t0
    cpu = cpu_seconds(pids) - cpu0
    if not report.complete:
        raise SystemExit(f"build into {out} is incomplete: {report.missing}")
    return report.tiles_written, seconds, cpu


def projection(rows: list[Row], features: str, area_km2: float, cores: int) -> list[str]:
    """Wall time for a square ``area_km2`` map at 0.15 m/px (1400x1200 tiles, overlap 0.25) on ``cores`` cores.

    Assumptions: the tile count of tilegen's own grid; the single-process s/tile measured here; the 2-worker
    LocalCluster scaling efficiency measured here holds up to ``cores`` (and, for comparison, 100%).
    """
    from tilegen.grid import step_px, tiles_along

    by_mode = {r.mode: r for r in rows if r.features == features}
    serial, cluster = by_mode.get("1 process"), by_mode.get("LocalCluster 2 workers")
    if serial is None or cluster is None:
        return []
    side_px = round(math.sqrt(area_km2) * 1000 / GSD)
    cols = tiles_along(side_px, TILE[0], step_px(TILE[0], OVERLAP))
    nrows = tiles_along(side_px, TILE[1], step_px(TILE[1], OVERLAP))
    n_tiles = cols * nrows
    s_per_tile = 1 / serial.tps
    efficiency = min(1.0, cluster.tps / (2 * serial.tps))
    one_core_h = n_tiles * s_per_tile / 3600
    measured_min = one_core_h * 60 / (cores * efficiency)
    ideal_min = one_core_h * 60 / cores
    cpu_min = n_tiles * cluster.cpu_per_tile / cores / 60
    parts = [
        f"- features={features}: {area_km2:g} km² at {GSD} m/px = {cols} x {nrows} = {n_tiles} tiles",
        f"({TILE[0]}x{TILE[1]} px, overlap {OVERLAP}).",
        f"Wall-clock basis: {s_per_tile:.2f} s/tile (1 process here) = {one_core_h:.1f} core-hours;",
        f"on {cores} cores at the measured 2-worker LocalCluster efficiency {efficiency:.0%}:",
        f"{measured_min:.0f} min (at 100%: {ideal_min:.0f} min).",
        "CPU basis (far less sensitive to the other jobs on this machine; it includes dask's background work",
        "per wall-clock second, which a slow wall clock inflates):",
        f"{cluster.cpu_per_tile:.2f} CPU s/tile in cluster mode (workers + scheduler + client)",
        f"on {cores} dedicated cores: {cpu_min:.1f} min.",
    ]
    return [" ".join(parts)]


def _warm(task: object) -> None:
    """Run one tile task into a scratch folder: imports, GDAL/PROJ set-up and the extractor's weights, i.e. what a
    long build pays once per worker process, so that the timed builds measure steady-state throughput."""
    from tilegen.build import run_tile_task

    run_tile_task(task)  # type: ignore[arg-type]


def _warm_task(raster: Path, features: str, scratch: Path) -> object:
    from tilegen.build import plan_build
    from tilegen.cluster import portable_tasks

    plan = plan_build([str(raster)], scratch, tile_size=TILE, overlap=OVERLAP, features=features)
    return portable_tasks(plan.tasks[:1])[0]


OVERHEAD: dict[str, float] = {}


def _noop(x: int) -> int:
    return x


def task_overhead(executor: object, n: int = 400) -> dict[str, float]:
    """Round-trip cost of a no-op task through ClusterExecutor + run_on_executor (scheduling, not work)."""
    from tilegen.cluster import run_on_executor

    t0 = time.perf_counter()
    done = sum(1 for _ in run_on_executor(range(n), executor, _noop))  # type: ignore[arg-type]
    seconds = time.perf_counter() - t0
    return {"tasks": done, "tasks_per_s": done / seconds, "ms_per_task": 1000 * seconds / done}


def bench_features(features: str, cols: int, rows_: int, root: Path) -> list[Row]:
    """Build the same map serially, with 2 local processes and on a 2-worker LocalCluster; check equal bytes."""
    from tilegen.cluster import ClusterExecutor

    raster = write_raster(root / f"area-{features}.tif", cols, rows_)
    warm = _warm_task(raster, features, root / f"warm-{features}")
    _warm(warm)  # in the parent; the forked pool workers inherit its state
    rows: list[Row] = []
    reference: dict[str, str] = {}
    for mode, workers in (("1 process", 1), ("2 processes", 2)):
        out = root / f"{features}-{workers}"
        n, s, cpu = run_build(raster, out, features, workers=workers)
        rows.append(Row(mode, features, n, s, cpu_s=cpu))
        reference = reference or tile_hashes(out)
        if tile_hashes(out) != reference:
            raise SystemExit(f"{mode} tiles differ from the serial build")
        print(f"  {mode:24s} features={features:8s} {n} tiles {s:7.2f} s", file=sys.stderr)
    t0 = time.perf_counter()
    with ClusterExecutor("local", n_workers=2, memory_limit="4GiB") as executor:
        executor.wait_for_workers(2)
        executor.client.run(_warm, warm)
        startup = time.perf_counter() - t0
        out = root / f"{features}-cluster"
        n, s, cpu = run_build(raster, out, features, executor=executor)
        if features == "none":
            OVERHEAD.update(task_overhead(executor))
    rows.append(Row("LocalCluster 2 workers", features, n, s, startup, cpu))
    if tile_hashes(out) != reference:
        raise SystemExit("cluster tiles differ from the serial build")
    print(f"  {'LocalCluster 2 workers':24s} features={features:8s} {n} tiles {s:7.2f} s", file=sys.stderr)
    return rows


def report(rows: list[Row], grids: dict[str, tuple[int, int]], load: tuple[float, float]) -> str:
    """The results as Markdown: conditions, table, projection and its assumptions."""
    lines = [
        f"Tiles of {TILE[0]}x{TILE[1]} px at {GSD} m/px (overlap {OVERLAP}) from a local GeoTIFF; "
        + ", ".join(f"features={f}: {c}x{r} tiles" for f, (c, r) in grids.items())
        + f". {os.cpu_count()} CPU cores, one thread per process (OMP_NUM_THREADS=1). Each mode builds the same "
        "map into a fresh folder after a warm-up tile (imports, GDAL/PROJ, weights) in every process; the builds "
        "are checked byte-identical. 'cluster start s' = LocalCluster start + warm-up, paid once per build. "
        f"Load average (1 min) before/after: {load[0]:.1f} / {load[1]:.1f} (with a load above the 2 cores, the "
        "speed-ups below are what other jobs left, not the code's scaling).",
        "",
        "| mode | features | tiles | build s | tiles/s | s/tile | speed-up | efficiency | CPU s/tile "
        "| cluster start s |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        base = next(b for b in rows if b.features == r.features and b.mode == "1 process")
        workers = 1 if r.mode == "1 process" else 2
        speedup = r.tps / base.tps
        start = f"{r.startup_s:.1f}" if r.startup_s else ""
        lines.append(
            f"| {r.mode} | {r.features} | {r.tiles} | {r.seconds:.2f} | {r.tps:.3f} | {1 / r.tps:.2f} | "
            f"{speedup:.2f}x | {speedup / workers:.0%} | {r.cpu_per_tile:.2f} | {start} |"
        )
    if OVERHEAD:
        need = ", ".join(f"{64 / (1 / r.tps):.0f}/s for features={r.features}" for r in rows if r.mode == "1 process")
        lines += [
            "",
            f"Scheduling cost: {OVERHEAD['tasks']:.0f} no-op tasks through the same ClusterExecutor path ran at "
            f"{OVERHEAD['tasks_per_s']:.0f} tasks/s here ({OVERHEAD['ms_per_task']:.1f} ms each; client, scheduler "
            f"and 2 workers sharing these cores). 64 busy workers need 64 / (s/tile) tasks/s: {need}.",
        ]
    lines += [
        "",
        "Projection, a 100 km² square map on 64 cores. Assumptions: tilegen's own grid for the tile count; the "
        "1-process s/tile measured here stands for one core of the cluster; the 2-worker LocalCluster efficiency "
        "measured here holds up to 64 workers (100% shown too); a local raster source on a shared filesystem "
        "or a prefilled tile cache (from a tile server the cluster-wide cap of 2 connections per host, not the "
        "cores, sets the pace of the download).",
        "",
    ]
    for features in grids:
        lines += projection(rows, features, 100.0, 64)
    return "\n".join(lines)


def record(text: str) -> None:
    """Replace the "cluster" section of bench/RESULTS.md (created when missing)."""
    try:
        from bench.results_md import record_section
    except ModuleNotFoundError:  # run as a script: bench/ itself is on sys.path
        from results_md import record_section

    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    record_section("cluster", f"`.venv/bin/python bench/bench_cluster.py` ({when})\n\n{text}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", default="6x4", help="COLSxROWS output tiles of the map without features")
    parser.add_argument("--features", default="aliked", help="extractor for the with-features runs ('' to skip)")
    parser.add_argument("--features-grid", default="2x2", help="COLSxROWS output tiles of the map with features")
    parser.add_argument("--quick", action="store_true", help="2x2 tiles without features, no feature runs")
    parser.add_argument("--no-record", action="store_true", help="do not update bench/RESULTS.md")
    args = parser.parse_args(argv)
    if args.quick:
        args.grid, args.features = "2x2", ""
    grids = {"none": tuple(int(v) for v in args.grid.split("x"))}
    if args.features:
        grids[args.features] = tuple(int(v) for v in args.features_grid.split("x"))
    load_before = os.getloadavg()[0]
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench-cluster-") as tmp:
        for features, (cols, nrows) in grids.items():
            rows += bench_features(features, cols, nrows, Path(tmp))
    text = report(rows, grids, (load_before, os.getloadavg()[0]))  # type: ignore[arg-type]
    print(text)
    if not (args.no_record or args.quick):
        record(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
