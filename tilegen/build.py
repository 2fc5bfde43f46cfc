"""Plan and build a map folder, one output tile at a time.

``plan_build`` turns the request into a :class:`BuildPlan` of small picklable :class:`TileTask` values;
``run_tile_task`` is a pure function (task in, :class:`TileResult` out) that renders and writes one tile
atomically and can run in any process; ``build_map`` orchestrates: checks the output folder, skips tiles
already complete, runs the tasks (in-process or in a process pool) and is the only writer of ``map.json``.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pyproj import CRS

import tilegen
from tilegen.cluster import cluster_results
from tilegen.grid import OutputGrid, bbox_to_crs, crs_to_bbox, intersects, make_grid
from tilegen.http import DEFAULT_CACHE_DIR, FetchConfig, install_process_limiters
from tilegen.providers import Provider, load_providers
from tilegen.sources import SourceSpec, native_ground_gsd, parse_source, raster_bounds_in
from tilegen.tiletask import TileResult, TileTask, feature_levels_of, features_complete, run_tile_task
from tilegen.xyz import expand_env, output_tile_xyz
from wildnav.atomic import is_partial, write_text_atomic
from wildnav.camera import CAMERA_PRESETS
from wildnav.errors import InvalidInputError, MapMismatchError, WildnavError
from wildnav.features import get_extractor
from wildnav.features.cache import features_summary
from wildnav.features.pyramid import DEFAULT_ALTITUDE_M, DEFAULT_CAMERA, levels_for_flights
from wildnav.features.registry import feature_levels, resolve_conf
from wildnav.geo import LngLatBbox, utm_crs_for, validate_bbox, xyz_ground_gsd, zoom_for_gsd
from wildnav.mapformat import ATTRIBUTION_NAME, MapFolder, MapManifest, TileRecord, settings_hash, sha256_file, tile_id
from wildnav.procs import THREADS_ENV, die_with_parent, pool_context, threads_per_worker

log = logging.getLogger(__name__)

DEFAULT_TILE_SIZE = (1400, 1200)
DEFAULT_MAX_SOURCE_TILES = 5000
EST_SOURCE_TILE_BYTES = 20_000  # typical 256 px JPEG
MANIFEST_SAVE_EVERY_S = 2.0
RESAMPLING_DEFAULT = "bilinear"


# ----------------------------------------------------------------------------------------------- values
@dataclass
class BuildPlan:
    """The planned build: grid, tasks, and the settings that define the map."""

    out: Path
    bbox: LngLatBbox
    grid: OutputGrid
    sources: tuple[SourceSpec, ...]
    tasks: list[TileTask]
    empty: list[str]  # grid cells no source covers (never written)
    zoom: int | None
    gsd: float
    settings: dict[str, Any]
    settings_hash: str
    source_tiles: int  # distinct remote source tiles to fetch (0 for local rasters)
    features: str = "none"
    levels: tuple[str, ...] = ()  # the cache levels of ``features`` written (base first)

    @property
    def bytes_estimate(self) -> int:
        """Rough download size (remote source tiles) plus output size (about 1.5 bytes per pixel)."""
        out = len(self.tasks) * self.grid.tile_width * self.grid.tile_height * 3 // 2
        return self.source_tiles * EST_SOURCE_TILE_BYTES + out

    def summary(self) -> dict[str, Any]:
        g = self.grid
        return {
            "out": str(self.out),
            "bbox": list(self.bbox),
            "crs": g.crs,
            "gsd_m": self.gsd,
            "zoom": self.zoom,
            "tile_size_px": [g.tile_width, g.tile_height],
            "grid": [g.rows, g.cols],
            "output_tiles": len(self.tasks),
            "empty_cells": len(self.empty),
            "source_tiles": self.source_tiles,
            "bytes_estimate": self.bytes_estimate,
            "levels": list(self.levels),
            "flights": self.settings.get("levels", {}),
            "sources": [s.describe() for s in self.sources],
        }


@dataclass
class BuildReport:
    """The outcome of ``build_map``."""

    map_dir: Path
    tiles_written: int = 0
    tiles_skipped: int = 0
    tiles_empty: int = 0
    missing: list[str] = field(default_factory=list)
    complete: bool = False
    planned: int = 0
    fetched: int = 0
    from_cache: int = 0
    holes: int = 0
    seconds: float = 0.0
    messages: dict[str, str] = field(default_factory=dict)

    @property
    def tiles_per_s(self) -> float:
        return self.tiles_written / self.seconds if self.seconds > 0 else 0.0


# ----------------------------------------------------------------------------------------------- planning
def _union_bbox(specs: Iterable[SourceSpec]) -> LngLatBbox:
    boxes = [crs_to_bbox(f.bounds, CRS.from_wkt(f.crs)) for s in specs for f in s.files]
    return validate_bbox(
        LngLatBbox(min(b.west for b in boxes), min(b.south for b in boxes), max(b.east for b in boxes),
                   max(b.north for b in boxes))
    )  # fmt: skip


def _check_features(name: str) -> str:
    name = (name or "none").lower()
    if name == "none":
        return name
    resolve_conf(name)  # unknown names raise InvalidInputError with the known ones
    return name


def plan_build(
    sources: list[str],
    out: str | Path,
    *,
    bbox: LngLatBbox | None = None,
    gsd: float | None = None,
    zoom: int | None = None,
    tile_size: tuple[int, int] = DEFAULT_TILE_SIZE,
    overlap: float = 0.25,
    crs: str | None = None,
    features: str = "none",
    offline: bool = False,
    tms: bool = False,
    providers: str | Path | dict[str, Provider] | None = None,
    cache_dir: str | Path | None = None,
    user_agent: str | None = None,
    resampling: str = RESAMPLING_DEFAULT,
    timeout: float = 20.0,
    retries: int = 5,
    backoff: float = 0.5,
    max_connections: int | None = None,
    placeholders: tuple[str, ...] = (),
    allow_restricted: bool = False,
    src_nodata: float | None = None,
    altitude: tuple[float, float] | None = None,
    camera: str | None = None,
    levels: Sequence[str] | None = None,
    **_ignored: Any,
) -> BuildPlan:
    """Work out the output grid and one task per output tile; reads only raster headers, fetches nothing.

    ``altitude`` (low, high metres above ground) and ``camera`` (a preset of ``wildnav.camera``) are the
    flights the map is for (default: ``wildnav.features.pyramid.DEFAULT_ALTITUDE_M``, ``DEFAULT_CAMERA``): they pick
    which cache levels of ``features`` are written (``wildnav.features.pyramid.levels_for_flights``), unless ``levels``
    names them. They are stored in the settings (``levels``) but not hashed: the tiles do not depend on them.
    """
    if not sources:
        raise InvalidInputError("at least one --source is needed")
    if resampling not in ("nearest", "bilinear", "cubic"):
        raise InvalidInputError(f"resampling must be nearest, bilinear or cubic, got {resampling!r}")
    features = _check_features(features)
    registry = providers if isinstance(providers, dict) else load_providers(providers)
    specs = tuple(
        parse_source(s, registry, tms=tms, allow_restricted=allow_restricted, placeholders=placeholders)
        for s in sources
    )
    rasters = [s for s in specs if s.kind == "raster"]
    remote = [s for s in specs if s.is_remote]
    for s in remote:
        expand_env(s.url)  # a missing {env:NAME} variable is an error now, not at the first request
    from_rasters = bbox is None
    if bbox is None:
        if remote:
            raise InvalidInputError("--bbox is required when a source is a tile server")
        bbox = _union_bbox(rasters)
    bbox = validate_bbox(bbox)
    lon_c, lat_c = bbox.center
    try:
        out_crs = CRS.from_user_input(crs) if crs else utm_crs_for(lon_c, lat_c)
    except Exception as exc:  # pyproj.exceptions.CRSError
        raise InvalidInputError(f"--crs {crs!r} is not a CRS pyproj knows: {exc}") from exc
    if not out_crs.is_projected:
        raise InvalidInputError(f"--crs must be a projected CRS in metres, got {crs!r}")
    if from_rasters:  # the rasters' own footprint, not the (larger) footprint of their lon/lat box
        fps = [raster_bounds_in(f, out_crs) for s in rasters for f in s.files]
        bounds = (min(b[0] for b in fps), min(b[1] for b in fps), max(b[2] for b in fps), max(b[3] for b in fps))
    else:
        bounds = bbox_to_crs(bbox, out_crs)

    # which raster files touch the bbox at all
    footprints = {
        id(s): [raster_bounds_in(f, out_crs) for f in s.files] for s in rasters
    }
    if rasters and not remote and not any(intersects(fp, bounds) for fps in footprints.values() for fp in fps):
        raise InvalidInputError(f"bbox {tuple(round(v, 6) for v in bbox)} is outside every source raster")

    max_zoom = min((s.max_zoom for s in remote), default=23)
    if zoom is not None:
        if not 0 <= zoom <= 30:
            raise InvalidInputError(f"--zoom must be in 0..30, got {zoom}")
        if remote and zoom > max_zoom:
            raise InvalidInputError(f"--zoom {zoom} is above the provider's maximum zoom {max_zoom}")
    if gsd is None:
        touching = [
            f for s in rasters for f, fp in zip(s.files, footprints[id(s)], strict=True) if intersects(fp, bounds)
        ]
        if touching:
            gsd = min(native_ground_gsd(f, out_crs) for f in touching)
            gsd = max(round(gsd, 4), 1e-4)
        elif zoom is not None:
            gsd = round(xyz_ground_gsd(zoom, lat_c), 4)
        elif remote and any(s.provider for s in remote):
            zoom = max_zoom
            gsd = round(xyz_ground_gsd(zoom, lat_c), 4)
        else:
            raise InvalidInputError("a tile-server source needs --gsd METRES or --zoom Z")
    if gsd <= 0:
        raise InvalidInputError(f"--gsd must be positive, got {gsd}")
    if remote and zoom is None:
        zoom = zoom_for_gsd(gsd, lat_c, max_zoom=30)
        if zoom > max_zoom:
            raise InvalidInputError(
                f"--gsd {gsd} needs zoom {zoom}, above the provider's maximum zoom {max_zoom} "
                f"(finest there: {xyz_ground_gsd(max_zoom, lat_c):.3f} m)"
            )

    anchor = (0.0, 0.0)
    for f in (f for s in rasters for f in s.files):
        if CRS.from_wkt(f.crs) == out_crs and abs(f.res[0] - gsd) < 1e-9 and abs(f.res[1] - gsd) < 1e-9:
            anchor = (f.bounds[0], f.bounds[3])  # keep the first such raster's pixel grid: no resampling
            break
    grid = make_grid(bounds, out_crs, gsd, tile_size, overlap, anchor=anchor)
    flights = _flights(altitude, camera)
    level_names = _plan_levels(features, gsd, (grid.tile_width, grid.tile_height), flights, levels)

    fetch = FetchConfig(
        cache_dir=str(Path(cache_dir).expanduser()) if cache_dir else str(DEFAULT_CACHE_DIR),
        offline=offline,
        user_agent=user_agent or tilegen.USER_AGENT,
        timeout=timeout,
        retries=retries,
        backoff=backoff,
        max_connections=max_connections,
    )
    copyright_text = "; ".join(s.attribution for s in specs if s.attribution)
    tasks: list[TileTask] = []
    empty: list[str] = []
    all_xyz: set[tuple[int, int, int]] = set()
    for row, col in grid.cells():
        tb = grid.tile_bounds(row, col)
        per_source = tuple(
            tuple(i for i, fp in enumerate(footprints[id(s)]) if intersects(fp, tb)) if s.kind == "raster" else ()
            for s in specs
        )
        if not remote and not any(per_source):
            empty.append(tile_id(row, col))
            continue
        n_src = 0
        if remote:
            tiles = output_tile_xyz(grid.crs, grid.tile_transform(row, col), grid.tile_width, grid.tile_height, zoom)
            all_xyz.update(tiles)
            n_src = len(tiles)
        tasks.append(
            TileTask(
                map_dir=str(Path(out)),
                tile_id=tile_id(row, col),
                row=row,
                col=col,
                width=grid.tile_width,
                height=grid.tile_height,
                transform=tuple(grid.tile_transform(row, col))[:6],  # type: ignore[arg-type]
                crs=grid.crs,
                sources=specs,
                raster_files=per_source,
                zoom=zoom if remote else None,
                resampling=resampling,
                fetch=fetch,
                features=features,
                copyright=copyright_text,
                source_tiles=n_src,
                src_nodata=src_nodata,
                levels=level_names,
            )
        )
    settings = {
        "format_version": 1,
        # rasters by absolute file path (a re-run from another folder is the same map), servers by URL
        "sources": [s.text if s.is_remote else [str(Path(f.path).resolve()) for f in s.files] for s in specs],
        "tms": [s.tms for s in specs],
        "bbox": [round(v, 9) for v in bbox],
        "crs": grid.crs,
        "gsd_m": gsd,
        "zoom": zoom if remote else None,
        "tile_size_px": [grid.tile_width, grid.tile_height],
        "overlap": overlap,
        "resampling": resampling,
        "src_nodata": src_nodata,
        "features": features,
        "grid_origin": [grid.origin_x, grid.origin_y],
        "levels": {**flights, **({"base": features, "names": list(level_names)} if features != "none" else {})},
    }
    return BuildPlan(
        out=Path(out),
        bbox=bbox,
        grid=grid,
        sources=specs,
        tasks=tasks,
        empty=empty,
        zoom=zoom if remote else None,
        gsd=gsd,
        settings=settings,
        settings_hash=map_settings_hash(settings),
        source_tiles=len(all_xyz),
        features=features,
        levels=level_names,
    )


def map_settings_hash(settings: dict[str, Any]) -> str:
    """The hash that identifies a map: of its settings but ``levels`` (which caches, not which tiles; a map
    built before the level rule resumes, and a re-run for other flights adds the levels they need)."""
    return settings_hash({k: v for k, v in settings.items() if k != "levels"})


def _flights(altitude: tuple[float, float] | None, camera: str | None) -> dict[str, Any]:
    """The flights a map is for, as stored in its settings (checked: a bad value is an InvalidInputError)."""

    lo, hi = altitude if altitude is not None else DEFAULT_ALTITUDE_M
    if not (0 < lo <= hi):
        raise InvalidInputError(f"--altitude must be LOW-HIGH metres above ground with 0 < LOW <= HIGH, got {lo}-{hi}")
    camera = camera or DEFAULT_CAMERA
    if camera not in CAMERA_PRESETS:
        raise InvalidInputError(f"unknown --camera {camera!r}; choose from {', '.join(sorted(CAMERA_PRESETS))}")
    return {"altitude_m": [float(lo), float(hi)], "camera": camera}


def _plan_levels(
    features: str, gsd: float, tile_size: tuple[int, int], flights: dict[str, Any], levels: Sequence[str] | None
) -> tuple[str, ...]:
    """The cache levels ``--features`` writes: ``levels`` when given (checked), else the rule's for ``flights``."""
    if features == "none":
        return ()

    possible = feature_levels(features, max(tile_size), fine=True)
    if levels:
        unknown = [lv for lv in levels if lv not in possible]
        if unknown:
            size = f"{tile_size[0]}x{tile_size[1]}"
            raise InvalidInputError(
                f"--levels {', '.join(unknown)}: not a level of {features} for {size} px tiles; "
                f"possible: {', '.join(possible)}"
            )
        return tuple(lv for lv in possible if lv == features or lv in levels)

    return tuple(levels_for_flights(features, gsd, tile_size, tuple(flights["altitude_m"]), flights["camera"]))


# ----------------------------------------------------------------------------------------------- orchestration
def _now() -> str:
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _prepare_folder(plan: BuildPlan, overwrite: bool) -> tuple[MapFolder, MapManifest | None]:
    """Check the output folder; return the previous manifest when it holds this same map."""
    folder = MapFolder(plan.out)
    root = folder.root
    if root.exists() and not root.is_dir():
        raise InvalidInputError(f"output {root} exists and is not a folder")
    previous: MapManifest | None = None
    if folder.exists():
        try:
            previous = folder.load()
        except WildnavError:
            if not overwrite:
                raise
            previous = None
        if previous is not None and previous.settings_hash != plan.settings_hash:
            if not overwrite:
                changed = sorted(
                    k for k in set(previous.settings) | set(plan.settings)
                    if previous.settings.get(k) != plan.settings.get(k)
                )  # fmt: skip
                raise MapMismatchError(
                    f"{root} holds a map built with different settings ({', '.join(changed) or 'settings hash'}); "
                    "use another --out or --overwrite"
                )
            previous = None
        if overwrite and previous is None:
            _clear_map(folder)
    elif not overwrite and root.is_dir() and any(p for p in root.iterdir() if not p.name.startswith(".")):
        raise MapMismatchError(f"output folder {root} is not empty and holds no map.json; use another --out")
    folder.tiles_dir.mkdir(parents=True, exist_ok=True)
    for p in folder.tiles_dir.iterdir():  # leftovers of an interrupted atomic write
        if is_partial(p):
            p.unlink(missing_ok=True)
    return folder, previous


def _clear_map(folder: MapFolder) -> None:
    """Remove a previous map's files (only the parts tilegen writes)."""
    for name in ("tiles", "features"):
        shutil.rmtree(folder.root / name, ignore_errors=True)
    for name in ("map.json", "map.csv", ATTRIBUTION_NAME, "preview.png"):
        (folder.root / name).unlink(missing_ok=True)


def attribution_text(plan: BuildPlan) -> str:
    """The text of ``ATTRIBUTION.txt``."""
    lines = [f"Map {plan.out.name} built by tilegen {tilegen.__version__}.", "", "Imagery sources:"]
    for s in plan.sources:
        lines.append(f"- {s.describe()['source']}")
        lines.append(f"  attribution: {s.attribution or '(none given; check the source terms)'}")
        lines.append(f"  licence: {s.licence or '(not recorded)'}")
        if s.kind == "raster":
            lines.append(f"  files: {len(s.files)} local raster(s)")
    lines.append("")
    lines.append("The imagery keeps its own licence; redistribute this map only where it allows.")
    return "\n".join(lines) + "\n"


def _manifest(plan: BuildPlan, records: dict[str, TileRecord], missing: list[str], created: str,
              layers: list[dict[str, Any]] | None = None) -> MapManifest:
    g = plan.grid
    grid_json = g.to_json()
    grid_json["empty"] = sorted(plan.empty)
    manifest = MapManifest(
        name=plan.out.resolve().name,
        crs=g.crs,
        gsd_m=plan.gsd,
        tile_width=g.tile_width,
        tile_height=g.tile_height,
        overlap=plan.settings["overlap"],
        bbox=plan.bbox,
        sources=[s.describe() for s in plan.sources],
        settings=plan.settings,
        settings_hash=plan.settings_hash,
        tool_version=f"tilegen {tilegen.__version__}",
        created=created,
        updated=_now(),
        complete=not missing,
        missing=sorted(missing),
        grid=grid_json,
        tiles=[records[k] for k in sorted(records)],
        layers=list(layers or []),
    )
    if plan.features != "none":
        for level in feature_levels_of(plan.features, plan.levels):
            extractor = get_extractor(level)
            manifest.features[extractor.name] = features_summary(manifest, extractor)
    return manifest


def _tile_is_complete(folder: MapFolder, rec: TileRecord, features: str, levels: Sequence[str] = ()) -> bool:
    path = folder.tile_path(rec)
    return path.is_file() and sha256_file(path) == rec.sha256 and features_complete(folder, rec, features, levels)


def _run_serial(tasks: list[TileTask]) -> Iterator[TileResult]:
    for task in tasks:
        yield run_tile_task(task)


def _pool_init(limits: dict[str, Any], parent_pid: int, threads: int) -> None:
    """Pool worker start: exit with the parent, share its HTTP caps, use ``threads`` CPU threads for torch."""
    die_with_parent(parent_pid)
    os.environ.setdefault(THREADS_ENV, str(threads))
    install_process_limiters(limits)


def _run_executor(tasks: list[TileTask], ex: Any, window: int) -> Iterator[TileResult]:
    """Run tasks on a ``concurrent.futures``-style executor with at most ``window`` in flight (bounded memory)."""
    pending: set[Future[TileResult]] = set()
    it = iter(tasks)
    try:
        while True:
            while len(pending) < window:
                task = next(it, None)
                if task is None:
                    break
                pending.add(ex.submit(run_tile_task, task))
            if not pending:
                break
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                yield fut.result()
    except BaseException:
        for fut in pending:
            fut.cancel()
        raise


def _run_pool(tasks: list[TileTask], workers: int) -> Iterator[TileResult]:
    """Run tasks in a local process pool; the per-host HTTP caps are shared by every worker process.

    The workers are spawned (never forked: the parent may have run torch already, see :mod:`wildnav.procs`),
    exit when this process dies, and split the CPU cores between them.
    """
    ctx = pool_context()
    hosts: dict[str, int] = {}
    for t in tasks[:1]:
        for s in t.sources:
            if s.is_remote:
                hosts[s.host] = t.fetch.max_connections or s.max_connections
    limits = {h: ctx.BoundedSemaphore(n) for h, n in hosts.items()}
    init = (limits, os.getpid(), threads_per_worker(workers))
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_pool_init, initargs=init) as ex:
        yield from _run_executor(tasks, ex, 2 * workers)


class _Progress:
    """tqdm on a terminal, plain log-style lines otherwise."""

    def __init__(self, total: int, enabled: bool, desc: str = "tiles") -> None:
        import sys

        self.total, self.n, self.enabled = total, 0, enabled
        self.bar = None
        self.tty = enabled and sys.stderr.isatty()
        self.last = 0.0
        if self.tty:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="tile", dynamic_ncols=True)

    def update(self, status: str) -> None:
        self.n += 1
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix_str(status, refresh=False)
        elif self.enabled:
            now = time.monotonic()
            if now - self.last >= 5.0 or self.n == self.total:
                self.last = now
                import sys

                print(f"tilegen: {self.n}/{self.total} tiles", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def build_map(
    sources: list[str],
    out: Path,
    *,
    bbox: LngLatBbox | None = None,
    gsd: float | None = None,
    zoom: int | None = None,
    tile_size: tuple[int, int] = DEFAULT_TILE_SIZE,
    overlap: float = 0.25,
    crs: str | None = None,
    features: str = "none",
    resume: bool = False,
    overwrite: bool = False,
    offline: bool = False,
    workers: int = 1,
    max_missing: int = 0,
    progress: bool = False,
    yes: bool = True,
    max_source_tiles: int = DEFAULT_MAX_SOURCE_TILES,
    plan: BuildPlan | None = None,
    executor: Any = None,
    scheduler: str | None = None,
    cluster_write: str = "workers",
    **more: Any,
) -> BuildReport:
    """Build (or complete) the map folder ``out``; see the README section "tilegen: building a map".

    A re-run into a folder holding the same map resumes it (``resume`` is accepted for clarity; a folder
    with other settings is refused unless ``overwrite``). ``report.complete`` is True when no planned
    tile is missing; the manifest lists the missing ones. ``executor`` (any ``concurrent.futures``-style
    executor, e.g. :class:`tilegen.cluster.ClusterExecutor`) replaces the local pool when given;
    ``scheduler`` (``"local"`` or ``tcp://HOST:8786``) runs the tasks on a dask cluster (README "Cluster builds");
    ``cluster_write`` ("workers" or "client") says who writes the tiles there.
    """
    t0 = time.perf_counter()
    if plan is None:
        plan = plan_build(
            sources, out, bbox=bbox, gsd=gsd, zoom=zoom, tile_size=tile_size, overlap=overlap, crs=crs,
            features=features, offline=offline, **more,
        )  # fmt: skip
    if plan.source_tiles > max_source_tiles and not yes and not offline:
        raise InvalidInputError(
            f"this build needs {plan.source_tiles} source tiles (> {max_source_tiles}); check with --dry-run, "
            "then re-run with --yes"
        )
    if workers < 1:
        raise InvalidInputError(f"--workers must be >= 1, got {workers}")
    folder, previous = _prepare_folder(plan, overwrite)
    if previous is not None and not resume:
        log.info("%s holds this map already: resuming", folder.root)
    created = previous.created if previous else _now()
    layers = previous.layers if previous is not None else []  # a refreshed map keeps its layers (tilegen refresh)
    records: dict[str, TileRecord] = {}
    if previous is not None:
        planned = {t.tile_id for t in plan.tasks}
        for rec in previous.tiles:
            if rec.id in planned and _tile_is_complete(folder, rec, plan.features, plan.levels):
                records[rec.id] = rec
    known_empty = set(previous.grid.get("empty", [])) if previous is not None else set()
    known_empty -= set(plan.empty)
    plan.empty.extend(sorted(known_empty))  # cells found empty by an earlier run are not re-rendered
    todo = [t for t in plan.tasks if t.tile_id not in records and t.tile_id not in known_empty]
    report = BuildReport(
        map_dir=folder.root, planned=len(plan.tasks), tiles_skipped=len(records), tiles_empty=len(known_empty)
    )
    missing: set[str] = {t.tile_id for t in todo}
    write_text_atomic(folder.root / ATTRIBUTION_NAME, attribution_text(plan))
    folder.save(_manifest(plan, records, sorted(missing), created, layers))
    bar = _Progress(len(todo), progress)
    last_save = time.monotonic()
    failed: dict[str, str] = {}
    try:
        if scheduler is not None or getattr(executor, "is_cluster", False):

            results = cluster_results(
                todo, scheduler=scheduler, executor=executor, n_workers=workers, write=cluster_write
            )
        elif executor is not None:
            results = _run_executor(todo, executor, max(2, 2 * workers))
        elif workers == 1 or len(todo) <= 1:
            results = _run_serial(todo)
        else:
            results = _run_pool(todo, workers)
        for res in results:
            report.fetched += res.fetched
            report.from_cache += res.from_cache
            report.holes += res.holes
            if res.status == "written" and res.record is not None:
                records[res.tile_id] = res.record
                missing.discard(res.tile_id)
                report.tiles_written += 1
            elif res.status == "empty":
                missing.discard(res.tile_id)
                plan.empty.append(res.tile_id)
                report.tiles_empty += 1
            else:
                failed[res.tile_id] = res.message
                log.warning("tile %s missing: %s", res.tile_id, res.message)
            bar.update(res.status)
            if time.monotonic() - last_save >= MANIFEST_SAVE_EVERY_S:
                folder.save(_manifest(plan, records, sorted(missing), created, layers))
                last_save = time.monotonic()
    finally:
        bar.close()
        folder.save(_manifest(plan, records, sorted(missing), created, layers))
    report.missing = sorted(missing)
    report.messages = failed
    report.complete = not missing
    report.seconds = time.perf_counter() - t0
    return report
