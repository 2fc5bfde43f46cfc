"""Planned against straight routes, both flown in simulation and localized with ``--track`` (issue 23).

    .venv/bin/python bench/bench_plan.py                        # the lake world, one real area, the demo timing
    .venv/bin/python bench/bench_plan.py --no-real --no-record  # quicker, print only

Each case: a map and its forecast (``wildnav.forecast.run_forecast``, 50 m grid, the flight's photometric level,
cached in bench/out/plan), ``wildnav plan --from --to`` (timed), then ``wildnav simulate --route route.geojson``
of the planned route and of the straight line (photos every ``speed x interval`` metres, heading along the route,
5 deg compass noise, 2.5 deg unrecorded tilt) and ``wildnav run --track`` of each; the measured fixes and worst
gap (``wildnav.plancheck.measured_gaps``: the gap between fixes as the plan counts it) beside the plan's expected
fixes and worst gap.

Cases:

* ``demo``: the demo map (``make demo``'s, made when absent), 5 m/s, a 8 s gap allowed: A and B 250 m apart either
  side of the corner of its lake (north-west), the straight line across the water's edge.
* ``lake``: a procedural world (``wildnav.world.generate_world``, seed 0, 1200 x 800 m at 0.3 m/px) with a round
  lake of 210 m radius in the middle (``lake_radius_m``) instead of the demo's shoreline in a corner; A and B
  450 m west and east of the lake's centre, so the straight line crosses 420 m of water.
* a real area of ``../shared/data/real/areas`` (``--area``, default ``ontario-rural``: a creek and uniform fields),
  its map built at the native GSD as bench_real builds it (cached in bench/out/real); flown at 60 m and 5 m/s (a
  field then fills a view) with a 10 s gap allowed; the flights are rendered from the original mosaic. Skipped
  when the data is absent.
* timing: the time ``wildnav plan`` takes on the demo map once its forecast (``wildnav forecast``'s default,
  photometric strong) exists (issue 23: at most 10 s on 2 cores): a transit and a survey, the whole command
  (Python start included).

The real area's transit is chosen on its forecast alone (:func:`pick_transit`), so its length criterion holds by
construction there; its flown gaps and fix counts are what it measures.

Prints the tables and writes them to bench/RESULTS.md, section "plan" (``--no-record``: print only).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.common import load_note, record  # noqa: E402

log = logging.getLogger("bench.plan")
OUT = ROOT / "bench" / "out" / "plan"
WILDNAV = [sys.executable, "-c", "from wildnav.cli import main; main()"]
LAKE_WORLD = {"size_px": (4000, 2667), "gsd_m": 0.3, "seed": 0, "lake_radius_m": 210.0}
LAKE_OFFSET_M = 450.0  # A and B this far west and east of the lake's centre
SPEED, INTERVAL, MAX_GAP_S, ALTITUDE = 10.0, 2.0, 20.0, 120.0
FORECAST_SPACING_M = 50.0


@dataclass
class Case:
    """One comparison: a raster to fly over, its map, and the transit's ends (lat, lon)."""

    name: str
    raster: Path
    map_dir: Path
    start: tuple[float, float]
    goal: tuple[float, float]
    max_gap_s: float = MAX_GAP_S
    speed: float = SPEED
    interval: float = INTERVAL
    altitude: float = ALTITUDE


def _env() -> dict[str, str]:
    path = [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(path)}


def wildnav(*args: str, check: bool = True) -> tuple[subprocess.CompletedProcess[str], float]:
    """Run ``wildnav ARGS`` (this checkout) and return it with its wall time."""
    t0 = time.perf_counter()
    res = subprocess.run([*WILDNAV, *args], capture_output=True, text=True, env=_env(), cwd=ROOT)
    dt = time.perf_counter() - t0
    if check and res.returncode not in (0, 1):
        raise RuntimeError(f"wildnav {' '.join(args)} failed ({res.returncode}):\n{res.stderr[-2000:]}")
    return res, dt


def lake_case() -> Case:
    """The lake world and its map (made when absent), A and B either side of the lake."""
    from tilegen.build import build_map
    from wildnav.geo import WGS84, transformer
    from wildnav.mapformat import MapFolder
    from wildnav.simulate import GeoSource
    from wildnav.world import generate_world

    world, map_dir = OUT / "lake" / "world.tif", OUT / "lake" / "map"
    if not world.is_file():
        generate_world(world, **LAKE_WORLD)
    if not (map_dir / "map.json").is_file() or not MapFolder(map_dir).load().complete:
        build_map([str(world)], map_dir, features="aliked", offline=True, resume=True, workers=1, progress=False)
    with GeoSource(world) as src:
        lon0, lat0 = src.center_lonlat
        crs = src.crs
    x0, y0 = transformer(WGS84, crs).transform(lon0, lat0)
    back = transformer(crs, WGS84)
    (la, oa), (lb, ob) = ((back.transform(x0 + dx, y0)[::-1]) for dx in (-LAKE_OFFSET_M, LAKE_OFFSET_M))
    return Case("lake", world, map_dir, (la, oa), (lb, ob))


REAL_FLIGHT = {"altitude": 60.0, "speed": 5.0, "interval": 2.0, "max_gap_s": 10.0}  # low and slow: a field fills a view


def real_case(area: str, photometric: str) -> Case | None:
    """A real area's native map (bench_real's, built when absent) and the transit :func:`pick_transit` chooses on
    its forecast; None without the data."""
    from bench.bench_real import MapSpec, areas_available, ensure_map

    areas = areas_available()
    if area not in areas:
        return None
    spec = MapSpec(area, "native", areas[area])
    ensure_map(spec, ["aliked"])
    fc = forecast_for(spec.folder, area, photometric, REAL_FLIGHT["altitude"])
    start, goal = pick_transit(fc, **{k: v for k, v in REAL_FLIGHT.items() if k != "altitude"})
    return Case(area, areas[area], spec.folder, start, goal, **REAL_FLIGHT)


def pick_transit(forecast_tif: Path, *, speed: float, interval: float, max_gap_s: float, min_m: float = 250.0,
                 max_m: float = 500.0) -> tuple[tuple[float, float], tuple[float, float]]:  # fmt: skip
    """The transit between two grid points that fix (one point away from the forecast's edge), ``min_m``-``max_m``
    apart, whose straight line has the longest expected gap among those the plan meets ``max_gap_s`` on within
    30 % more length: chosen on the forecast alone, before anything is flown."""
    import itertools

    import numpy as np

    from wildnav.geo import WGS84, transformer
    from wildnav.plan import Forecast, evaluate, plan_transit

    fc = Forecast.read(forecast_tif)
    p = fc.fix_rate
    h, w = p.shape
    to_wgs = transformer(fc.crs, WGS84)
    inner = [(r, c) for r in range(1, h - 1) for c in range(1, w - 1)
             if p[r, c] >= 0.5 and np.isfinite(p[r - 1:r + 2, c - 1:c + 2]).all()]  # fmt: skip
    xy = {rc: np.array(fc.transform * (rc[1] + 0.5, rc[0] + 0.5)) for rc in inner}
    scored = []
    for a, b in itertools.combinations(inner, 2):
        d = float(np.hypot(*(xy[a] - xy[b])))
        if min_m <= d <= max_m:
            rep, _ = evaluate(fc, np.array([xy[a], xy[b]]), speed_mps=speed, interval_s=interval, max_gap_s=max_gap_s,
                              to_wgs84=to_wgs)  # fmt: skip
            if not rep.meets_gap:
                scored.append((rep.worst_gap_s, -d, a, b))
    ll = {rc: tuple(round(v, 7) for v in to_wgs.transform(*xy[rc])[::-1]) for rc in inner}  # as run_case passes them
    for _, _, a, b in sorted(scored, reverse=True)[:40]:
        route, straight = plan_transit(fc, ll[a], ll[b], speed_mps=speed, interval_s=interval, max_gap_s=max_gap_s)
        if route.report.meets_gap and route.report.length_m <= 1.3 * straight.report.length_m:
            log.info("transit %s -> %s: straight gap %.0f s", a, b, straight.report.worst_gap_s)
            return ll[a], ll[b]
    raise SystemExit(f"bench_plan: no transit on {forecast_tif} whose straight line misses {max_gap_s:g} s and "
                     "whose plan meets it")


def forecast_for(map_dir: Path, name: str, photometric: str, altitude: float = ALTITUDE) -> Path:
    """The map's forecast at the flight's photometric level and height (run once, then reused)."""
    from wildnav.forecast import run_forecast

    out = OUT / name / f"forecast-{photometric}-{altitude:g}m.tif"
    if not out.is_file():
        rep = run_forecast(map_dir, out, spacing_m=FORECAST_SPACING_M, altitude_m=altitude, photometric=photometric,
                           max_points=400, seed=0)  # fmt: skip
        log.info("forecast %s: %d points, %.2f s/point", name, len(rep.evaluated), rep.seconds_per_point)
    return out


def run_case(case: Case, photometric: str, seed: int) -> dict[str, Any]:
    """Plan, fly both routes, localize them with --track: the plan's reports and the measured gaps."""
    from wildnav.plancheck import measured_gaps

    fc = forecast_for(case.map_dir, case.name, photometric, case.altitude)
    out = OUT / case.name / f"plan-{photometric}-{case.altitude:g}m"
    common = ["--speed", f"{case.speed:g}", "--interval", f"{case.interval:g}"]
    res, plan_s = wildnav("plan", "--map", str(case.map_dir), "--forecast", str(fc), "--from",
                          f"{case.start[0]:.7f},{case.start[1]:.7f}", "--to", f"{case.goal[0]:.7f},{case.goal[1]:.7f}",
                          "--max-gap-s", f"{case.max_gap_s:g}", "--altitude", f"{case.altitude:g}", *common,
                          "--out", str(out))  # fmt: skip
    print(res.stdout, end="", flush=True)
    gj = json.loads((out / "route.geojson").read_text())
    reports = {f["properties"]["route"]: f["properties"] for f in gj["features"]
               if f["geometry"]["type"] == "LineString"}  # fmt: skip
    rows = []
    for name in ("planned", "straight"):
        flight = out / f"flight-{name}"
        shutil.rmtree(flight, ignore_errors=True)  # no photos of an earlier route left in it
        wildnav("simulate", "--raster", str(case.raster), "--route", str(out / "route.geojson"), "--route-name", name,
                *common, "--altitude", f"{case.altitude:g}", "--photometric", photometric, "--seed", str(seed),
                "--out", str(flight))  # fmt: skip
        csv_path = out / f"results-{name}.csv"
        t0 = time.perf_counter()
        wildnav("run", "--map", str(case.map_dir), "--photos", str(flight), "--truth", str(flight / "truth.csv"),
                "--track", "--no-progress", "--out", str(csv_path))  # fmt: skip
        run_s = time.perf_counter() - t0
        m = measured_gaps(csv_path, case.interval)
        rep = reports[name]
        rows.append({"case": case.name, "route": name, "length_m": rep["length_m"], "photos": m.photos,
                     "plan_photos": rep["photos"], "expected": rep["expected_fixes"], "measured": m.fixes,
                     "wrong": m.wrong_fixes, "gap_expected_s": rep["worst_gap_s"], "gap_measured_s": m.worst_gap_s,
                     "p_gap": rep["p_gap_exceeds"], "run_s": run_s})  # fmt: skip
    planned, straight = rows
    return {"case": case.name, "rows": rows, "plan_s": plan_s, "plan_rc": res.returncode, "max_gap_s": case.max_gap_s,
            "photometric": photometric, "longer": planned["length_m"] / straight["length_m"] - 1.0,
            "png": flown_figure(out / "flown.png", case.raster, fc, out, f"{case.name}: planned and straight, flown "
                                f"and localized with --track (max gap {case.max_gap_s:g} s)")}  # fmt: skip


def flown_figure(path: Path, raster: Path, forecast_tif: Path, plan_dir: Path, title: str) -> Path:
    """The raster under the forecast's heat map, with both routes and their photos, marked by what ``wildnav run
    --track`` made of them (fix: a dot, no fix: a red cross), for docs/plan.md."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import rasterio
    from rasterio.enums import Resampling
    from rasterio.vrt import WarpedVRT

    from wildnav.atomic import atomic_path
    from wildnav.geo import WGS84, transformer
    from wildnav.plan import Forecast

    fc = Forecast.read(forecast_tif)
    h, w = fc.fix_rate.shape
    x0, y0 = fc.transform * (0, 0)
    x1, y1 = fc.transform * (w, h)
    to_map = transformer(WGS84, fc.crs)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    with rasterio.open(raster) as src, WarpedVRT(src, crs=fc.crs) as vrt:
        f = max(vrt.width, vrt.height) / 600
        img = vrt.read([1, 2, 3], out_shape=(3, round(vrt.height / f), round(vrt.width / f)),
                       resampling=Resampling.average)  # fmt: skip
        b = vrt.bounds
    ax.imshow(np.moveaxis(img, 0, -1), extent=(b.left, b.right, b.bottom, b.top))
    im = ax.imshow(np.ma.masked_invalid(fc.fix_rate), extent=(x0, x1, y1, y0), cmap="RdYlGn", vmin=0, vmax=1,
                   alpha=0.35)  # fmt: skip
    ax.set_xlim(min(x0, x1), max(x0, x1))
    ax.set_ylim(min(y0, y1), max(y0, y1))
    fig.colorbar(im, ax=ax, label="forecast fix rate", shrink=0.8)
    gj = json.loads((plan_dir / "route.geojson").read_text())
    for name, colour in (("straight", "k"), ("planned", "b")):
        line = next(f for f in gj["features"] if f["properties"].get("route") == name and f["geometry"]["type"]
                    == "LineString")  # fmt: skip
        xs, ys = to_map.transform(*zip(*line["geometry"]["coordinates"], strict=True))
        ax.plot(xs, ys, colour + ("--" if name == "straight" else "-"), lw=1.2, label=name)
        with (plan_dir / f"results-{name}.csv").open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        px, py = to_map.transform([float(r["true_longitude"]) for r in rows], [float(r["true_latitude"]) for r in rows])
        fixed = np.array([r["status"] == "fix" for r in rows])
        px, py = np.asarray(px), np.asarray(py)
        ax.scatter(px[fixed], py[fixed], s=10, c=colour, zorder=3)
        ax.scatter(px[~fixed], py[~fixed], s=22, c="r", marker="x", zorder=3)
    ax.scatter([], [], s=10, c="grey", label="photo: fix")
    ax.scatter([], [], s=22, c="r", marker="x", label="photo: no fix")
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_aspect("equal")
    ax.legend(loc="lower right", fontsize=7)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return path


DEMO_ENDS = ((3, 1), (0, 5))  # forecast grid (row, col): the straight line cuts the corner of the lake
DEMO_FLIGHT = {"speed": 5.0, "interval": 2.0, "max_gap_s": 8.0}


def demo_case(photometric: str) -> Case:
    """The demo map (``make demo``'s, made when absent): a transit whose straight line cuts the lake's corner."""
    from bench.bench_sitl import DEMO_MAP, DEMO_WORLD, ensure_demo
    from wildnav.geo import WGS84, transformer
    from wildnav.plan import Forecast

    ensure_demo()
    fc = Forecast.read(forecast_for(DEMO_MAP, "demo", photometric))
    back = transformer(fc.crs, WGS84)
    a, b = (tuple(back.transform(*(fc.transform * (c + 0.5, r + 0.5)))[::-1]) for r, c in DEMO_ENDS)
    return Case("demo", DEMO_WORLD, DEMO_MAP, a, b, **DEMO_FLIGHT)


def demo_timing() -> list[dict[str, Any]]:
    """``wildnav plan`` on the demo map, its forecast made first (not timed): a transit and a survey."""
    from bench.bench_sitl import DEMO_MAP, ensure_demo
    from wildnav.geo import WGS84, transformer
    from wildnav.plan import Forecast

    ensure_demo()
    fc_path = forecast_for(DEMO_MAP, "demo", "strong")  # wildnav forecast's default level
    fc = Forecast.read(fc_path)
    back = transformer(fc.crs, WGS84)
    rows, cols = fc.fix_rate.shape

    def ll(r: float, c: float) -> str:
        lon, lat = back.transform(*(fc.transform * (c + 0.5, r + 0.5)))
        return f"{lat:.7f},{lon:.7f}"

    area = OUT / "demo" / "area.geojson"
    corners = [ll(r, c) for r, c in ((1, 1), (1, cols - 2), (rows - 4, cols - 2), (rows - 4, 1), (1, 1))]
    ring = [[float(v.split(",")[1]), float(v.split(",")[0])] for v in corners]
    area.write_text(json.dumps({"type": "Polygon", "coordinates": [ring]}))
    jobs = {
        "transit (the demo case's, 250 m round the lake's corner)": [
            "--from", ll(*DEMO_ENDS[0]), "--to", ll(*DEMO_ENDS[1]), "--speed", "5", "--max-gap-s", "8"],
        "survey (12 directions, 60 m lines)": ["--area", str(area), "--spacing", "60"],
    }  # fmt: skip
    out = []
    for label, args in jobs.items():
        res, dt = wildnav("plan", "--map", str(DEMO_MAP), "--forecast", str(fc_path), *args,
                          "--out", str(OUT / "demo" / f"plan-{len(out)}"))  # fmt: skip
        out.append({"job": label, "seconds": dt, "rc": res.returncode})
    return out


def tables(results: list[dict[str, Any]], timing: list[dict[str, Any]]) -> str:
    lines = ["| case | route | length | photos | expected fixes | measured fixes | expected vs measured | wrong fixes "
             "| worst gap: plan | worst gap: flown | P(gap > max) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for res in results:
        for r in res["rows"]:
            diff = (r["expected"] - r["measured"]) / r["measured"] if r["measured"] else float("nan")
            lines.append(f"| {r['case']} | {r['route']} | {r['length_m']:.0f} m | {r['photos']} | {r['expected']:.1f} "
                         f"| {r['measured']} | {100 * diff:+.0f} % | {r['wrong']} | {r['gap_expected_s']:.0f} s "
                         f"| {r['gap_measured_s']:.0f} s | {r['p_gap']:.2f} |")  # fmt: skip
    lines += ["", "| case | max gap | planned longer by | planned flown gap <= max | straight flown gap > max "
              "| fix counts within 15 % | wildnav plan |", "|---|---|---|---|---|---|---|"]
    for res in results:
        p, s = res["rows"]
        agree = all(r["measured"] and abs(r["expected"] - r["measured"]) <= 0.15 * r["measured"] for r in res["rows"])
        lines.append(f"| {res['case']} | {res['max_gap_s']:g} s | {100 * res['longer']:.0f} % "
                     f"| {'yes' if p['gap_measured_s'] <= res['max_gap_s'] else 'NO'} "
                     f"| {'yes' if s['gap_measured_s'] > res['max_gap_s'] else 'NO'} | {'yes' if agree else 'NO'} "
                     f"| {res['plan_s']:.1f} s (exit {res['plan_rc']}) |")  # fmt: skip
    if timing:
        lines += ["", "| demo map: wildnav plan | wall time | exit |", "|---|---|---|"]
        lines += [f"| {t['job']} | {t['seconds']:.1f} s | {t['rc']} |" for t in timing]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--area", default="ontario-rural", help="the real area (../shared/data/real/areas)")
    ap.add_argument("--no-real", action="store_true", help="the procedural world only")
    ap.add_argument("--no-demo", action="store_true", help="no timing of wildnav plan on the demo map's forecast")
    ap.add_argument("--photometric", default="mild", help="the flights' and the forecasts' level")
    ap.add_argument("--seed", type=int, default=1, help="the flights' seed")
    ap.add_argument("--no-record", action="store_true", help="print the tables only")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    t0, load0 = time.time(), os.getloadavg()[0]
    cases = [demo_case(args.photometric), lake_case()]
    if not args.no_real:
        real = real_case(args.area, args.photometric)
        if real is None:
            print(f"bench_plan: {args.area} is not in ../shared/data/real/areas: the real area is skipped")
        else:
            cases.append(real)
    results = [run_case(c, args.photometric, args.seed) for c in cases]
    timing = [] if args.no_demo else demo_timing()
    body = tables(results, timing)
    print(body)
    if not args.no_record:
        when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(t0))
        cmd = " ".join([".venv/bin/python bench/bench_plan.py", *(argv if argv is not None else sys.argv[1:])])
        record("plan", f"{load_note()} at the end\n\n`{cmd}`"
                       f" ({when}, {time.time() - t0:.0f} s, load average {load0:.1f} at the start, 2 CPU cores; "
                       f"flights and forecasts at photometric {args.photometric}, seed {args.seed}):\n\n{body}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
