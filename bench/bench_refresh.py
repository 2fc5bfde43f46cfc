"""The refresh loop (issue 22): flight 1 in a new state over the old map, `tilegen refresh`, flight 2 over the result.

    .venv/bin/python bench/bench_refresh.py                          # both worlds, the real areas, ALIKED and SIFT
    .venv/bin/python bench/bench_refresh.py --no-real --states winter --extractors sift   # quicker

Per cell (world, state, extractor), with the map of the old state (summer, 45 deg sun from the north-west):

- **R1**: flight 1 (lawn-mower lines east-west and their turns, ``--photos1`` photos, 120 m, 30 m and 3 s apart)
  in the new state over the old map (``wildnav run``'s code path: :class:`wildnav.flight.FlightSession`,
  results.csv with homographies);
- ``tilegen refresh`` of a copy of the map (hard links: the originals are never written) from flight 1's results
  by ALIKED (the default extractor: SIFT fixes nothing in winter, so a SIFT-only loop could never start), caching
  the cell's extractor only (base level);
- **R2**: flight 2 (lines north-south over the same ground: overlapping, a different path, other headings, ``--photos2``
  photos) in the same state over the refreshed map; **R2'**: the same flight over the un-refreshed map; **own**: the
  same flight over a map built in its own state (procedural worlds: ``tilegen build`` of the world rendered in that
  state; real areas: the old map's tiles with the season's colour shift, caches recomputed). Target: R2 >= 95 % of
  own.

States: procedural worlds (``demo``: the demo's, ``w9``: bench_change's second world) in ``winter``, ``spring``
(fields ploughed), ``change`` (25 % changed) and ``low-sun`` (15 deg from 120 deg); the real areas
(``../shared/data/real/areas``, skipped when absent; the maps bench_real builds) with the ``winter`` colour shift,
the only honest change without land cover and heights. A fix > 50 m off is wrong; "2 sigma" is the share of the
fixes within 2 sigma_m. Prints a table and records it in bench/RESULTS.md, section "refresh"; ``--plot CELL``
(default ``demo/winter/sift``) writes docs/img/refresh_loop.png (flight 2 before and after the refresh).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.bench_change import STATES, W9, ensure_worlds  # noqa: E402
from bench.bench_real import VIEW_BOX_M, MapSpec, _local_box, areas_available, ensure_map  # noqa: E402
from bench.common import WRONG_M, load_note, record  # noqa: E402
from wildnav.world.state import WorldState  # noqa: E402

log = logging.getLogger("bench.refresh")
OUT = ROOT / "bench" / "out" / "refresh"
PLOT = ROOT / "docs" / "img" / "refresh_loop.png"
ALTITUDE = 120.0
STEP_M, INTERVAL_S = 30.0, 3.0  # 10 m/s between photos
SPAN_M = 240.0  # both flights inside the central square of this side (clipped to the flyable area)
REFRESH_FROM = "aliked"  # the extractor whose flight-1 fixes make the layer
PROC_STATES = ("winter", "spring", "change", "low-sun")
REAL_STATES = ("winter",)
_ = W9


def lawnmower(source: Path, n: int, north_south: bool, box_m: float | None, margin_m: float) -> list[Any]:
    """``n`` photos ``STEP_M`` apart along parallel lines (east-west, or north-south) and the turns between them, inside
    the source (or its central ``box_m`` square) less ``margin_m``; heading along the line."""
    import numpy as np

    from wildnav.geo import WGS84, transformer
    from wildnav.simulate import Waypoint

    frame, (x0, y0, x1, y1) = _local_box(source, box_m or 1e9)
    x0, y0, x1, y1 = x0 + margin_m, y0 + margin_m, x1 - margin_m, y1 - margin_m
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2  # the flights share the central SPAN_M square
    x0, x1 = max(x0, cx - SPAN_M / 2), min(x1, cx + SPAN_M / 2)
    y0, y1 = max(y0, cy - SPAN_M / 2), min(y1, cy + SPAN_M / 2)
    length = (y1 - y0) if north_south else (x1 - x0)
    across = (x1 - x0) if north_south else (y1 - y0)
    per_line = max(2, min(n, int(length // STEP_M) + 1))
    lines = max(1, math.ceil(n / per_line))
    gap = min(across / max(lines - 1, 1), 3 * STEP_M)
    pts: list[tuple[float, float, float]] = []
    for li in range(lines):
        c = (across - gap * (lines - 1)) / 2 + li * gap
        if li:  # the turn to the next line, photographed on the way (every STEP_M, as along the lines)
            turns = max(0, math.ceil(gap / STEP_M) - 1)
            last = pts[-1]
            for k in range(1, turns + 1):
                u = k / (turns + 1)
                if north_south:
                    pts.append((last[0] + u * gap, last[1], 90.0))
                else:
                    pts.append((last[0], last[1] - u * gap, 180.0))
        for k in range(per_line):
            a = k * STEP_M if li % 2 == 0 else (per_line - 1 - k) * STEP_M
            a += (length - (per_line - 1) * STEP_M) / 2
            if north_south:
                pts.append((x0 + c, y0 + a, 0.0 if li % 2 == 0 else 180.0))
            else:
                pts.append((x0 + a, y1 - c, 90.0 if li % 2 == 0 else 270.0))
    pts = pts[:n]
    arr = np.array(pts, float)
    lon, lat = transformer(frame, WGS84).transform(arr[:, 0], arr[:, 1])
    return [Waypoint(float(a), float(b), float(h)) for a, b, h in zip(lon, lat, arr[:, 2], strict=True)]


def flights(name: str, source: Path, state: WorldState, n1: int, n2: int, box_m: float | None) -> tuple[Path, Path]:
    """Flight 1 and flight 2 of a cell (rendered once into bench/out/refresh/flights)."""
    from wildnav.camera import camera_preset
    from wildnav.simulate import TRUTH_NAME, footprint_radius_m, simulate_flight

    margin = footprint_radius_m(camera_preset("h20t", width=1024), ALTITUDE, 7.5) + 5.0
    out = []
    for k, (n, ns) in enumerate(((n1, False), (n2, True)), start=1):
        folder = OUT / "flights" / f"{name}-{state.slug()}-f{k}-n{n}-t"  # -t: the turns are photographed
        if not (folder / TRUTH_NAME).is_file():
            simulate_flight(source, folder, waypoints=lawnmower(source, n, ns, box_m, margin), altitude_m=ALTITUDE,
                            photometric="mild", heading_noise_deg=5.0, tilt_noise_deg=2.5, seed=20 + k, state=state,
                            interval_s=INTERVAL_S)  # fmt: skip
        out.append(folder)
    return out[0], out[1]


#: localizer options of every flight (``--no-base-places``: a layer tile's fix is not placed by its original)
CONF: dict[str, Any] = {}


def fly(map_dir: Path, photos: Path, ext: str, out_csv: Path) -> dict[str, Any]:
    """``wildnav run --map MAP --photos PHOTOS --truth truth.csv --extractor EXT --out CSV`` (base level only)."""
    import wildnav.flight as wf
    from wildnav.localize import build_localizer

    real = wf.build_localizer
    wf.build_localizer = lambda *a, **k: build_localizer(*a, **{**k, "levels": [], **CONF})  # the base level only
    try:
        session = wf.FlightSession(map_dir, wf.FlightOptions(out=out_csv, extractor=ext, truth=photos / "truth.csv"),
                                   [photos])  # fmt: skip
        rows = session.run()
    finally:
        wf.build_localizer = real
    fixes = [r for r in rows if r.is_fix and r.error_m is not None]
    errs = [r.error_m for r in fixes]
    cov = [r for r in fixes if r.extra.get("sigma_m") and r.error_m <= 2 * r.extra["sigma_m"]]
    return {"n": len(rows), "fixes": len(fixes), "wrong": sum(e > WRONG_M for e in errs),
            "median_m": statistics.median(errs) if errs else math.nan,
            "cov2": len(cov) / len(fixes) if fixes else math.nan,
            "on_layer": sum(1 for r in fixes if r.extra.get("layer") not in (None, "base")),
            "placed": sum(1 for r in fixes if r.extra.get("found_on_layer")),
            "results": rows}  # fmt: skip


def link_copy(src: Path, dst: Path) -> Path:
    """A copy of a map whose files are hard links (refresh never writes an original; map.json is replaced by a
    rename, which leaves the original's inode alone)."""
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, copy_function=os.link, ignore=shutil.ignore_patterns("layers", ".*"))
    return dst


def own_state_map(name: str, world: Path, state: WorldState, base_map: Path, exts: list[str], real: bool) -> Path:
    """The map of the flight's own state: built from the world rendered in it (procedural), or the old map's tiles
    with the season's colour shift (real areas); caches of ``exts`` (base level)."""
    import numpy as np
    import rasterio

    from tilegen.build import build_map
    from tilegen.tiffio import write_tile_tiff
    from wildnav.features import get_extractor
    from wildnav.features.mapjob import compute_map_features
    from wildnav.mapformat import MapFolder, sha256_file
    from wildnav.simulate.change import season_shift, world_in_state

    out = OUT / "own" / f"{name}-{state.slug()}"
    folder = MapFolder(out)
    if not (out / "map.json").is_file() or not folder.load().complete:
        if real:
            shutil.rmtree(out, ignore_errors=True)
            shutil.copytree(base_map, out, ignore=shutil.ignore_patterns("features", "layers", ".*"))
            m = folder.load()
            for t in m.tiles:
                p = folder.tile_path(t)
                with rasterio.open(p) as ds:
                    rgb, valid = ds.read([1, 2, 3]), ds.dataset_mask() > 0
                shifted = season_shift(np.moveaxis(rgb, 0, -1), str(state.season), valid)
                write_tile_tiff(p, np.moveaxis(shifted, -1, 0), valid, t.affine, m.crs)
                t.sha256, t.keypoints = sha256_file(p), {}
            m.features = {}
            folder.save(m)
        else:
            build_map([str(world_in_state(world, state))], out, offline=True, resume=True, workers=1, progress=False)
    m = folder.load()
    for e in exts:
        if e not in m.features:
            compute_map_features(folder, m, get_extractor(e))
    return out


def cell_row(world: str, state: str, ext: str, r1: dict, r2: dict, r2p: dict, own: dict, tiles: int,
             stale: float, seconds: float) -> dict[str, Any]:
    return {"world": world, "state": state, "extractor": ext, "r1": r1, "r2": r2, "r2p": r2p, "own": own,
            "tiles": tiles, "stale": stale, "seconds": seconds}  # fmt: skip


def _pct(d: dict) -> str:
    return f"{d['fixes']}/{d['n']}"


def _m(d: dict) -> str:
    return "-" if math.isnan(d["median_m"]) else f"{d['median_m']:.2f}"


def _c(d: dict) -> str:
    return "-" if math.isnan(d["cov2"]) else f"{100 * d['cov2']:.0f} %"


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| world | state | extractor | R1 | R2' (old map) | R2 (refreshed) | own-state | R2 / own | R2 on layer "
             "(+ found on it, placed by base) | median err R1 / R2' / R2 / own (m) | 2 sigma R1 / R2' / R2 / own "
             "| wrong | layer tiles (stale) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        a, b, c, d = r["r1"], r["r2p"], r["r2"], r["own"]
        ratio = f"{100 * c['fixes'] / d['fixes']:.0f} %" if d["fixes"] else "-"
        wrong = sum(x["wrong"] for x in (a, b, c, d))
        lines.append(f"| {r['world']} | {r['state']} | {r['extractor']} | {_pct(a)} | {_pct(b)} | {_pct(c)} | "
                     f"{_pct(d)} | {ratio} | {c['on_layer']}/{c['fixes']} (+{c['placed']}) | "
                     f"{_m(a)} / {_m(b)} / {_m(c)} / {_m(d)} | "
                     f"{_c(a)} / {_c(b)} / {_c(c)} / {_c(d)} | {wrong} | {r['tiles']} ({r['stale']:.2f}) |")
    return "\n".join(lines)


def plot(cell: str, results: dict[str, Any], map_dir: Path) -> Path:
    """Flight 2 over the old map (left) and the refreshed one (right): truth, fixes, refreshed tiles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from wildnav.geo import local_transformer
    from wildnav.mapformat import MapFolder, layer_records

    m = MapFolder(map_dir).load()
    lat0, lon0 = m.centre()
    proj = local_transformer(lat0, lon0)
    fig, axes = plt.subplots(1, 2, figsize=(7.2, 3.4), dpi=80, sharex=True, sharey=True)
    refreshed = {t for r in layer_records(m) for t in r.tiles}
    for ax, key, title in zip(axes, ("r2p", "r2"), ("old map (R2')", "after tilegen refresh (R2)"), strict=True):
        rows = results[key]["results"]
        for t in m.tiles:
            x, y = proj.transform(*t.corner_lonlats().T)
            ax.fill(x, y, facecolor="#9ecae1" if (key == "r2" and t.id in refreshed) else "none",
                    edgecolor="#bbbbbb", lw=0.5, alpha=0.5)
        f1 = results["r1"]["results"]
        if key == "r2":
            ax.plot(*proj.transform([r.true_longitude for r in f1], [r.true_latitude for r in f1]), "--",
                    color="#3182bd", lw=0.8, label="flight 1")  # fmt: skip
        tx, ty = proj.transform([r.true_longitude for r in rows], [r.true_latitude for r in rows])
        ax.plot(tx, ty, "-", color="green", lw=1, label="flight 2 (truth)")
        fx = [(r.longitude, r.latitude) for r in rows if r.is_fix]
        if fx:
            x, y = proj.transform(*zip(*fx, strict=True))
            ax.plot(x, y, "o", color="red", ms=3, label="fix")
        miss = [(r.true_longitude, r.true_latitude) for r in rows if not r.is_fix]
        if miss:
            x, y = proj.transform(*zip(*miss, strict=True))
            ax.plot(x, y, "x", color="black", ms=4, label="no fix")
        n = results[key]
        ax.set_title(f"{title}: {n['fixes']}/{n['n']} fixes", fontsize=9)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=7, loc="lower left")
    axes[1].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"{cell}: flight 2 (north-south) after flight 1 (east-west) refreshed the blue tiles", fontsize=9)
    # the tiles are drawn in the map centre's local frame (metres east and north)
    fig.tight_layout()
    PLOT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(PLOT)
    plt.close(fig)
    return PLOT


def run_cell(name: str, world: Path, base_map: Path, st: str, state: WorldState, ext: str, n1: int, n2: int,
             box: float | None, real: bool) -> tuple[dict[str, Any], dict[str, Any], Path]:
    from tilegen.refresh import refresh_map
    from wildnav.errors import InvalidInputError
    from wildnav.mapformat import MapFolder, layer_records

    t0 = time.time()
    f1, f2 = flights(name, world, state, n1, n2, box)
    work = OUT / "work" / f"{name}-{st}-{ext}"
    work.mkdir(parents=True, exist_ok=True)
    r1 = fly(base_map, f1, ext, work / "r1.csv")
    # the refresh takes flight 1's fixes by the default extractor (ALIKED): a SIFT cell gets a layer it can match
    src_csv = work / "r1.csv" if ext == REFRESH_FROM else work / f"r1-{REFRESH_FROM}.csv"
    if ext != REFRESH_FROM:
        fly(base_map, f1, REFRESH_FROM, src_csv)
    refreshed = link_copy(base_map, work / "map")
    try:
        refresh_map(refreshed, [f1], src_csv, extractors=[ext], levels=False, layer=f"{st}-1")
    except InvalidInputError as exc:  # no fix passed the bars: the map stays as it was
        log.warning("%s/%s/%s: %s", name, st, ext, exc)
    recs = layer_records(MapFolder(refreshed).load())
    q = [v for r in recs for v in r.quality.values()]
    stale = statistics.mean(v["stale"] for v in q) if q else math.nan
    r2 = fly(refreshed, f2, ext, work / "r2.csv")
    r2p = fly(base_map, f2, ext, work / "r2p.csv")
    own = fly(own_state_map(name, world, state, base_map, [ext], real), f2, ext, work / "own.csv")
    row = cell_row(name, st, ext, r1, r2, r2p, own, len(q), stale, time.time() - t0)
    return row, {"r1": r1, "r2": r2, "r2p": r2p}, refreshed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--extractors", default="aliked,sift")
    ap.add_argument("--states", default=",".join(PROC_STATES), help="procedural states, comma list")
    ap.add_argument("--worlds", default="demo,w9")
    ap.add_argument("--no-real", action="store_true", help="procedural worlds only")
    ap.add_argument("--areas", default="", help="real areas, comma list (default: all present)")
    ap.add_argument("--photos1", type=int, default=20)
    ap.add_argument("--photos2", type=int, default=12)
    ap.add_argument("--plot", default="demo/winter/sift", help="the cell of docs/img/refresh_loop.png")
    ap.add_argument("--no-record", action="store_true", help="print the table only")
    ap.add_argument("--no-base-places", action="store_true",
                    help="a refreshed layer tile's fix stays on the layer (the localizer before base_places)")
    ap.add_argument("--no-twins", action="store_true",
                    help="a refused layer tile does not hand its place to its twin (the localizer before it)")
    ap.add_argument("--section", default="refresh", help="the bench/RESULTS.md section recorded")
    args = ap.parse_args(argv)
    if args.no_base_places:
        CONF["base_places"] = False
    if args.no_twins:
        CONF["twin_after_failure"] = False
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    exts = [e for e in args.extractors.split(",") if e]
    t0, load0 = time.time(), os.getloadavg()[0]
    cells: list[tuple[str, Path, Path, str, WorldState, float | None, bool]] = []
    worlds = ensure_worlds(exts)
    for name in [w for w in args.worlds.split(",") if w]:
        world, map_dir = worlds[name]
        for st in args.states.split(","):
            cells.append((name, world, map_dir, st, STATES[st], None, False))
    if not args.no_real:
        for area, source in areas_available().items():
            if args.areas and area not in args.areas.split(","):
                continue
            spec = MapSpec(area, "box", source, None, VIEW_BOX_M)
            ensure_map(spec, exts)
            for st in REAL_STATES:
                cells.append((area, source, spec.folder, st, WorldState(season=st), VIEW_BOX_M, True))
    rows = []
    for name, world, map_dir, st, state, box, real in cells:
        for ext in exts:
            row, res, refreshed = run_cell(name, world, map_dir, st, state, ext, args.photos1, args.photos2, box, real)
            rows.append(row)
            print(table([row]).splitlines()[-1], flush=True)
            if f"{name}/{st}/{ext}" == args.plot:
                print(f"plot: {plot(args.plot, res, refreshed)}", flush=True)
    body = table(rows)
    print(body)
    if not args.no_record:
        when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(t0))
        cmd = " ".join(argv or sys.argv[1:])
        record(args.section, f"{load_note()}\n\n`.venv/bin/python bench/bench_refresh.py {cmd}` "
                          f"({when}, {time.time() - t0:.0f} s, load average {load0:.1f} at the start, 2 CPU cores; "
                          f"flight 1: {args.photos1} photos east-west, flight 2: {args.photos2} north-south, "
                          f"{ALTITUDE:.0f} m, {STEP_M:.0f} m / {INTERVAL_S:.0f} s apart):\n\n{body}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
