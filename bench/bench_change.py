"""Maps that age (issue 22): a map of one state, flights of another: seasons, the sun, changed ground.

    .venv/bin/python bench/bench_change.py                           # both worlds, the real areas, ALIKED
    .venv/bin/python bench/bench_change.py --views 6 --no-real       # quicker
    .venv/bin/python bench/bench_change.py --extractors aliked,sift  # extractors side by side
    .venv/bin/python bench/bench_change.py --options '{"retry_top": 0}' --worlds demo,ontario-rural  # no retry

Procedural worlds (their map is summer, 45 deg sun from the north-west, unchanged): ``demo`` is the demo's
world and map (``make demo`` first: it is made when absent), ``w9`` a second world (seed 9, 4200x3000 px at
0.15 m, its map built here with the same ``tilegen build`` defaults). The flights are rendered in each state by
``wildnav simulate``'s world states (``wildnav.world.state``): ``summer`` (the map's own state: the control),
``winter``, ``autumn``, ``spring``, ``change`` (25 % of the area changed), ``low-sun`` (15 deg from the
east-south-east, 120 deg: long shadows the other way).

Real areas (``../shared/data/real/areas``; skipped when absent; maps of the central 700 m square at the native
GSD, cached in bench/out/real like bench_real's): the same flights with ``wildnav simulate``'s season colour
shift (``summer`` = none), the only honest change without land cover and heights.

Views: ``--views`` per cell, 80-150 m, half a short flight and half random (bench_real's waypoints), compass
noise 5 deg, unrecorded tilt 2.5 deg, mild photometric change; with heading. A fix > 50 m off is wrong; "within
2 sigma" is of the fixes; "retried" counts the views whose top-ranked tile was matched again with all its
keypoints (wildnav.localize.retry), and in brackets the fixes that retry gave. Prints a table and writes it to
bench/RESULTS.md, section "change" (``--no-record``: print only; ``--rows FILE``: every photo's outcome as JSON lines;
``--summary before=A.jsonl after=B.jsonl``: such files side by side, summed by world kind, extractor and season).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.bench_real import OUT as REAL_OUT  # noqa: E402
from bench.bench_real import (  # noqa: E402
    VIEW_BOX_M,
    MapSpec,
    _waypoints,
    areas_available,
    ensure_map,
    localize_photo,
    make_localizer,
)
from bench.bench_sitl import DEMO_MAP, DEMO_WORLD, ensure_demo  # noqa: E402
from bench.common import WRONG_M, load_note, record  # noqa: E402
from wildnav.world.state import WorldState  # noqa: E402

log = logging.getLogger("bench.change")
OUT = ROOT / "bench" / "out" / "change"
W9 = {"size_px": (4200, 3000), "gsd_m": 0.15, "seed": 9}
STATES: dict[str, WorldState] = {
    "summer": WorldState(), "winter": WorldState(season="winter"), "autumn": WorldState(season="autumn"),
    "spring": WorldState(season="spring"), "change": WorldState(change=0.25),
    "low-sun": WorldState(sun_elevation_deg=15.0, sun_azimuth_deg=120.0),
}  # fmt: skip
REAL_STATES = ("summer", "autumn", "winter", "spring")
ALTITUDES = (80.0, 150.0)


def ensure_worlds(extractors: list[str]) -> dict[str, tuple[Path, Path]]:
    """``{name: (world raster, its summer map)}`` for the procedural worlds (made when absent)."""
    from tilegen.build import build_map
    from wildnav.features import get_extractor
    from wildnav.features.mapjob import compute_map_features
    from wildnav.mapformat import MapFolder
    from wildnav.world import generate_world

    ensure_demo()
    w9 = OUT / "w9" / "world.tif"
    m9 = OUT / "w9" / "map"
    if not w9.is_file():
        generate_world(w9, **W9)
    if not (m9 / "map.json").is_file() or not MapFolder(m9).load().complete:
        build_map([str(w9)], m9, features=extractors[0], offline=True, resume=True, workers=1,
                  progress=sys.stderr.isatty())  # fmt: skip
    for m in (DEMO_MAP, m9):  # other extractors: their caches added as `tilegen features` does
        folder = MapFolder(m)
        for ext in extractors:
            if ext not in folder.load().features:
                compute_map_features(folder, folder.load(), get_extractor(ext), progress=False)
    return {"demo": (DEMO_WORLD, DEMO_MAP), "w9": (w9, m9)}


def flight(source: Path, state: WorldState, name: str, views: int, seed: int, box_m: float | None) -> Path:
    """``views`` photos of ``source`` in ``state`` (rendered once into bench/out/change/flights)."""
    from wildnav.simulate import TRUTH_NAME, simulate_flight

    out = OUT / "flights" / f"{name}-{state.slug()}-v{views}-s{seed}"
    if (out / TRUTH_NAME).is_file():
        return out
    wps = _waypoints(source, views, ALTITUDES, box_m or 1e9, seed)
    simulate_flight(source, out, waypoints=wps, photometric="mild", heading_noise_deg=5.0, tilt_noise_deg=2.5,
                    seed=seed, state=state)  # fmt: skip
    return out


def run_cell(loc: Any, folder: Path, rows_out: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """One cell's numbers (``rows_out``: every photo's outcome appended)."""
    from wildnav.results import read_truth
    from wildnav.simulate import TRUTH_NAME

    truth = read_truth(folder / TRUTH_NAME)
    rows = [localize_photo(loc, p, truth.get(p.name.lower())) for p in sorted(folder.glob("DJI_*.JPG"))]
    if rows_out is not None:
        rows_out.extend(rows)
    fixes = [r for r in rows if r["status"] == "fix" and r["error_m"] is not None]
    errs = [r["error_m"] for r in fixes]
    covered = [r for r in fixes if r["sigma_m"] and r["error_m"] <= 2 * r["sigma_m"]]
    return {"views": len(rows), "fixes": len(fixes), "within25": sum(e <= 25 for e in errs),
            "wrong": sum(e > WRONG_M for e in errs), "median_m": statistics.median(errs) if errs else math.nan,
            "within_2sigma": len(covered) / len(fixes) if fixes else math.nan,
            "s_per_photo": statistics.median([r["time_s"] for r in rows]) if rows else math.nan,
            "mean_s": statistics.fmean([r["time_s"] for r in rows]) if rows else math.nan,
            "retried": sum(bool(r.get("retried")) for r in rows),
            "retry_fixes": sum(r.get("method") == "retry" for r in fixes),
            "no_fix": sorted({r["status"] for r in rows if r["status"] != "fix"})}  # fmt: skip


def table(results: list[dict[str, Any]]) -> str:
    lines = ["| world | state | extractor | fixes | within 25 m | wrong (> 50 m) | median error | within 2 sigma "
             "| s/photo | mean s | retried (its fixes) | no_fix reasons |", "|---" * 12 + "|"]
    for r in results:
        v = r["views"]
        lines.append(f"| {r['world']} | {r['state']} | {r['extractor']} | {r['fixes']}/{v} | "
                     f"{100 * r['within25'] / v:.0f} % | {r['wrong']} | {r['median_m']:.2f} m | "
                     f"{100 * r['within_2sigma']:.0f} % | {r['s_per_photo']:.2f} | {r['mean_s']:.2f} | "
                     f"{r['retried']} ({r['retry_fixes']}) | {', '.join(r['no_fix']) or '-'} |")
    return "\n".join(lines)


def summary(runs: dict[str, list[dict[str, Any]]], real: set[str]) -> str:
    """The ``--rows`` files of several runs side by side, summed by kind of world (``real``: the real areas),
    extractor and season (the map's, ``summer``, or another state), with what the retries cost."""

    def group(r: dict[str, Any]) -> tuple[str, str, str]:
        return ("real areas" if r["world"] in real else "procedural", r["extractor"],
                "summer (same season)" if r["state"] == "summer" else "other states")  # fmt: skip

    lines = ["| views | run | n | fixes | wrong (> 50 m) | within 2 sigma | mean s/photo | photos retried | fixes by "
             "the retry | retry s per retried photo (mean, max) |", "|---" * 10 + "|"]  # fmt: skip
    keys = sorted({group(r) for rows in runs.values() for r in rows},
                  key=lambda k: (k[0] != "procedural", k[1], k[2] != "summer (same season)"))  # fmt: skip
    for k in keys:
        for name, rows in runs.items():
            rs = [r for r in rows if group(r) == k]
            fixes = [r for r in rs if r["status"] == "fix" and r["error_m"] is not None]
            covered = sum(bool(r["sigma_m"]) and r["error_m"] <= 2 * r["sigma_m"] for r in fixes)
            spent = [r.get("retry_s") or 0.0 for r in rs if r.get("retried")]
            cost = f"{statistics.fmean(spent):.2f}, {max(spent):.2f}" if spent else "-"
            lines.append(f"| {', '.join(k)} | {name} | {len(rs)} | {len(fixes)} | "
                         f"{sum(r['error_m'] > WRONG_M for r in fixes)} | {100 * covered / max(1, len(fixes)):.0f} % | "
                         f"{statistics.fmean(r['time_s'] for r in rs):.2f} | {len(spent)} | "
                         f"{sum(r.get('method') == 'retry' for r in fixes)} | {cost} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=10, help="views per cell")
    ap.add_argument("--extractors", default="aliked", help="comma list (the maps get their caches)")
    ap.add_argument("--states", default=",".join(STATES), help="procedural states, comma list")
    ap.add_argument("--no-real", action="store_true", help="procedural worlds only")
    ap.add_argument("--worlds", default="", help="comma list of worlds and real areas (default: all)")
    ap.add_argument("--options", default="", help='localizer options as JSON, e.g. \'{"retry_top": 0}\'')
    ap.add_argument("--rows", type=Path, help="write every photo's outcome to this file (JSON lines)")
    ap.add_argument("--summary", nargs="+", metavar="NAME=ROWS",
                    help="localize nothing: the --rows files of earlier runs side by side, summed (see summary())")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--no-record", action="store_true", help="print the table only")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    if args.summary:
        runs = {s.split("=", 1)[0]: [json.loads(line) for line in Path(s.split("=", 1)[-1]).read_text().splitlines()]
                for s in args.summary}  # fmt: skip
        print(summary(runs, set(areas_available())))
        return 0
    extractors = [e for e in args.extractors.split(",") if e]
    worlds = {w for w in args.worlds.split(",") if w}
    options = json.loads(args.options) if args.options else None
    photo_rows: list[dict[str, Any]] = []
    t0, load0 = time.time(), os.getloadavg()[0]
    results: list[dict[str, Any]] = []
    cells: list[tuple[str, Path, Path, str, WorldState, float | None]] = []
    for name, (world, map_dir) in ensure_worlds(extractors).items():
        for st in args.states.split(","):
            cells.append((name, world, map_dir, st, STATES[st], None))
    if not args.no_real:
        for area, source in areas_available().items():
            if worlds and area not in worlds:
                continue
            spec = MapSpec(area, "box", source, None, VIEW_BOX_M)
            ensure_map(spec, extractors)
            for st in REAL_STATES:
                cells.append((area, source, spec.folder, st, WorldState(season=st), VIEW_BOX_M))
    locs: dict[tuple[Path, str], Any] = {}
    for name, world, map_dir, st, state, box in cells:
        if worlds and name not in worlds:
            continue
        folder = flight(world, state, name, args.views, args.seed, box)
        for ext in extractors:
            key = (map_dir, ext)
            if key not in locs:
                locs[key] = make_localizer(map_dir, ext, options)
            n0 = len(photo_rows)
            r = {"world": name, "state": st, "extractor": ext, **run_cell(locs[key], folder, photo_rows)}
            for row in photo_rows[n0:]:
                row.update(world=name, state=st, extractor=ext)
            results.append(r)
            print(table([r]).splitlines()[-1], flush=True)
    body = table(results)
    print(body)
    if args.rows:
        args.rows.write_text("".join(json.dumps(row, default=str) + "\n" for row in photo_rows))
    if not args.no_record:
        note = load_note()
        when, maps = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(t0)), REAL_OUT.relative_to(ROOT)
        record("change", f"{note}\n\n`.venv/bin/python bench/bench_change.py {' '.join(argv or sys.argv[1:])}` "
                         f"({when}, {time.time() - t0:.0f} s, load average {load0:.1f} at the start, 2 CPU cores; "
                         f"real-area maps in {maps}):\n\n{body}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
