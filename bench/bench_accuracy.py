"""Benchmark: accuracy and time per photo on simulated flights over several maps, vs the original algorithm.

    .venv/bin/python -m bench accuracy                  # all maps, all conditions
    .venv/bin/python -m bench accuracy -- --quick       # fewer photos, synthetic map only
    .venv/bin/python bench/bench_accuracy.py --help

Maps (built once with ``tilegen.build.build_map`` and cached in ``bench/out/accuracy/``; ``--rebuild``
builds them again, which is what the build time and peak RSS are measured on; a cached map reports the
numbers of the run that built it):

* ``synthetic``: the offline demo's world (``wildnav.world``, seed 0, 4400x3600 px at 0.15 m/px, EPSG:3067)
  in 1400x1200 px tiles with 25 % overlap and ALIKED caches;
* every raster in ``../shared/data/rasters/`` (real orthophotos in 5 CRSs, 400-2048 px): they are smaller
  than one standard tile, so each gets tiles of ~1.4x the photo footprint (e.g. 224x192 px for a 400 px
  raster) and photos whose footprint is ~40 % of the raster's short side (a low "altitude"); the photo
  width matches the raster's resolution (at least 256 px).

Conditions per map: ``mild`` (mild photometric change, 5 deg compass noise), ``strong`` (strong change:
exposure, gamma, colour cast, cloud shadows, blur, noise, JPEG 60-85) and ``strong+bias`` (strong, plus a
constant 12 deg compass bias). All views have 2.5 deg tilt noise that the metadata does not record.

Times are medians over photos, split into read+rotate (decode + north-up view), extract, rank, match
(verification: the coarse window, LightGlue over the top tiles and the homography) and geometry (decision and
the rest of the call), from the localizer's own ``stage_s``. The
original algorithm (``wildnav.baseline.BaselineLocalizer``: every tile re-extracted and matched for every
photo, same extractor and matcher) runs on the first ``--baseline-photos`` photos of the ``mild`` flight in
the same run; the ratio is its median time over ours on those same photos.

Each map's numbers are saved in ``bench/out/accuracy/<map>/results.json`` as soon as it is done, and the
table (printed and written to bench/RESULTS.md after every map) merges the maps measured by earlier runs,
each marked with when it was measured (``--no-merge``: only this run's maps), so ``--maps NAME`` re-measures
one map without losing the others.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

try:
    from bench.common import WRONG_M
    from bench.common import metres as _m
    from bench.common import pct as _pct
except ModuleNotFoundError:  # run as a script: bench/ itself is on sys.path
    from common import WRONG_M
    from common import metres as _m
    from common import pct as _pct

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out" / "accuracy"
SHARED_RASTERS = Path(os.environ.get("WILDNAV_SHARED_DATA", ROOT.parent / "shared" / "data")) / "rasters"
WORLD_PX = (4400, 3600)
CONDITIONS = {
    "mild": {"photometric": "mild", "heading_bias_deg": 0.0},
    "strong": {"photometric": "strong", "heading_bias_deg": 0.0},
    "strong+bias": {"photometric": "strong", "heading_bias_deg": 12.0},
}
STAGES = ("read+rotate", "extract", "rank", "match", "geometry")

log = logging.getLogger("bench.accuracy")


@dataclass
class MapSpec:
    name: str
    source: Path
    tile_size: tuple[int, int]
    altitude_m: float
    width: int
    photos: int
    crs: str | None = None
    gsd: float | None = None
    note: str = ""


@dataclass
class BuildInfo:
    tiles: int
    seconds: float
    peak_rss_mb: float
    when: str
    cached: bool = False


@dataclass
class Row:
    map: str
    condition: str
    photos: int
    fixes: int
    within: dict[int, int]
    mean_err: float | None
    median_err: float | None
    wrong: int
    times: list[float] = field(default_factory=list)
    stages: dict[str, list[float]] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------------------
# maps
# ---------------------------------------------------------------------------------------------------------


def _round16(v: float) -> int:
    return max(64, round(v / 16.0) * 16)


def raster_spec(path: Path, photos: int) -> MapSpec | None:
    """Tile size, photo width and altitude that fit a small real raster (see the module docstring)."""
    from wildnav.camera import camera_preset
    from wildnav.errors import WildnavError
    from wildnav.simulate import GeoSource, flyable_rect, footprint_radius_m

    try:
        with GeoSource(path) as src:
            short_px = min(src.bounds[2] - src.bounds[0], src.bounds[3] - src.bounds[1]) / src.res
            gsd = src.gsd_m
            frac = 0.4
            for _ in range(12):
                foot_px = frac * short_px
                width = int(min(1024, max(256, round(foot_px))))
                cam = camera_preset("h20t", width=width)
                ground_w = foot_px * gsd
                altitude = ground_w / (2 * math.tan(math.atan(cam.width / 2 / cam.fx)))
                _, (x0, y0, x1, y1) = flyable_rect(src, footprint_radius_m(cam, altitude, 7.5))
                if x1 - x0 > 0.05 * short_px * gsd and y1 - y0 > 0.05 * short_px * gsd:
                    break
                frac *= 0.85
            else:
                return None
    except WildnavError as exc:
        log.warning("skipping %s: %s", path.name, exc)
        return None
    tile_w = _round16(1.4 * foot_px)
    return MapSpec(path.stem, path, (tile_w, _round16(tile_w * 6 / 7)), round(altitude, 2), width, photos,
                   gsd=None, note=f"{short_px:.0f} px short side, {gsd:.3f} m/px")


def build_map_measured(spec: MapSpec, extractor: str, rebuild: bool) -> BuildInfo:
    """Build (or reuse) the map of ``spec`` in a child process; its wall time and peak RSS."""
    map_dir = OUT / spec.name / "map"
    info_path = OUT / spec.name / "build.json"
    if not rebuild and info_path.is_file() and (map_dir / "map.json").is_file():
        # caches of a higher precision than today's configuration (made before it changed) are converted, as
        # `tilegen features` converts them (no re-extraction; nothing to do when they are current)
        subprocess.run([sys.executable, "-m", "tilegen", "features", "--map", str(map_dir), "--extractor", extractor,
                        "--no-progress"], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        info = BuildInfo(**{**json.loads(info_path.read_text()), "cached": True})
        return info
    code = (
        "import sys, json\n"
        "from pathlib import Path\n"
        "from tilegen.build import build_map\n"
        f"r = build_map([{str(spec.source)!r}], Path({str(map_dir)!r}), tile_size={spec.tile_size!r}, "
        f"crs={spec.crs!r}, gsd={spec.gsd!r}, features={extractor!r}, offline=True, overwrite=True)\n"
        "print(json.dumps({'tiles': r.tiles_written + r.tiles_skipped, 'complete': r.complete}))\n"
    )
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    out = proc.stdout.read() if proc.stdout else ""
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    secs = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"tilegen build of {spec.name} failed (exit {proc.returncode})")
    res = json.loads(out.strip().splitlines()[-1])
    info = BuildInfo(int(res["tiles"]), secs, usage.ru_maxrss / 1024.0, time.strftime("%Y-%m-%d %H:%M UTC",
                                                                                       time.gmtime()))
    info_path.write_text(json.dumps({k: v for k, v in info.__dict__.items() if k != "cached"}))
    return info


# ---------------------------------------------------------------------------------------------------------
# the localizer's stage times (its own ``stage_s``)
# ---------------------------------------------------------------------------------------------------------


def localize_timed(loc: Any, path: Path) -> tuple[Any, dict[str, float], float]:
    """One photo through the localizer, with the seconds of each stage: decode and the views as read+rotate, then
    the localizer's own ``stage_s`` (extract, rank, and verify as "match": matcher and homography), the rest as
    geometry (decision, position)."""
    from wildnav.photos import load_photo

    t0 = time.perf_counter()
    image, meta = load_photo(path)
    decode = time.perf_counter() - t0
    res = loc.localize(image, meta, filename=path.name)
    total = time.perf_counter() - t0
    own = res.extra.get("stage_s", {})
    st = {"read+rotate": decode + own.get("views", 0.0), "extract": own.get("extract", 0.0),
          "rank": own.get("rank", 0.0), "match": own.get("verify", 0.0)}
    st["geometry"] = max(0.0, total - sum(st.values()))
    return res, st, total


# ---------------------------------------------------------------------------------------------------------
# the benchmark
# ---------------------------------------------------------------------------------------------------------


def evaluate(spec: MapSpec, extractor: str, baseline_photos: int, conditions: list[str],
             seed: int) -> tuple[list[Row], dict[str, Any]]:
    from wildnav.baseline import BaselineLocalizer
    from wildnav.localize import single_localizer
    from wildnav.results import read_truth, score, truth_for
    from wildnav.simulate import TRUTH_NAME, simulate_flight
    from wildnav.simulate import read_truth as read_sim_truth

    map_dir = OUT / spec.name / "map"
    loc = single_localizer(map_dir, extractor)
    base = BaselineLocalizer(loc)  # shares the extractor/matcher objects
    rows: list[Row] = []
    speed: dict[str, Any] = {"tiles": len(loc.tiles), "ours": [], "baseline": [], "baseline_fix50": 0,
                             "baseline_n": 0}
    for cond in conditions:
        flight = OUT / spec.name / f"flight_{cond.replace('+', '_')}"
        for stale in flight.glob("DJI_*.JPG"):  # photos of an earlier run with another --photos
            stale.unlink()
        simulate_flight(spec.source, flight, count=spec.photos, altitude_m=spec.altitude_m, width=spec.width,
                        path="random", seed=seed, tilt_noise_deg=2.5, heading_noise_deg=5.0, **CONDITIONS[cond])
        truth = read_truth(flight / TRUTH_NAME)
        photos = [flight / name for name in sorted(read_sim_truth(flight / TRUTH_NAME))]
        row = Row(spec.name, cond, len(photos), 0, {10: 0, 25: 0, 50: 0}, None, None, 0,
                  stages={s: [] for s in STAGES})
        errs = []
        for i, p in enumerate(photos):
            res, st, total = localize_timed(loc, p)
            score(res, truth_for(p.name, truth))
            row.times.append(total)
            for s in STAGES:
                row.stages[s].append(st.get(s, 0.0))
            if res.is_fix and res.error_m is not None:
                row.fixes += 1
                errs.append(res.error_m)
                for k in row.within:
                    row.within[k] += res.error_m <= k
                row.wrong += res.error_m > WRONG_M
            log.info("%s %s %s: %s err=%s %.2fs", spec.name, cond, p.name, res.status,
                     f"{res.error_m:.1f}" if res.error_m is not None else "-", total)
            if cond == conditions[0] and i < baseline_photos:
                t0 = time.perf_counter()
                b = base.localize(p)
                speed["baseline"].append(time.perf_counter() - t0)
                speed["ours"].append(total)
                score(b, truth_for(p.name, truth))
                speed["baseline_n"] += 1
                speed["baseline_fix50"] += bool(b.is_fix and b.error_m is not None and b.error_m <= WRONG_M)
        row.mean_err = statistics.fmean(errs) if errs else None
        row.median_err = statistics.median(errs) if errs else None
        rows.append(row)
    return rows, speed


def tables(specs: list[MapSpec], builds: dict[str, BuildInfo], rows: list[Row], speeds: dict[str, dict[str, Any]],
           extractor: str) -> str:
    out = ["### Accuracy on simulated flights", "",
           "| map | tiles (px) | condition | photos | fix rate | <=10 m | <=25 m | <=50 m | mean err m | "
           "median err m | wrong fixes (>50 m) |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    by = {s.name: s for s in specs}
    for r in rows:
        s = by[r.map]
        out.append(f"| {r.map} | {builds[r.map].tiles} ({s.tile_size[0]}x{s.tile_size[1]}) | {r.condition} | "
                   f"{r.photos} | {_pct(r.fixes, r.photos)} | {_pct(r.within[10], r.photos)} | "
                   f"{_pct(r.within[25], r.photos)} | {_pct(r.within[50], r.photos)} | {_m(r.mean_err)} | "
                   f"{_m(r.median_err)} | {r.wrong} of {r.fixes} |")
    tot = sum(r.photos for r in rows)
    out.append(f"| **all** | | | {tot} | {_pct(sum(r.fixes for r in rows), tot)} | "
               f"{_pct(sum(r.within[10] for r in rows), tot)} | {_pct(sum(r.within[25] for r in rows), tot)} | "
               f"{_pct(sum(r.within[50] for r in rows), tot)} | | | {sum(r.wrong for r in rows)} of "
               f"{sum(r.fixes for r in rows)} |")
    out += ["", f"### Time per photo ({extractor}, median seconds; baseline = original algorithm, same run)", "",
            "| map | tiles | photo px | total | " + " | ".join(STAGES) + " | baseline | baseline / ours | "
            "baseline <=50 m |", "|---" * (7 + len(STAGES)) + "|"]
    for s in specs:
        rs = [r for r in rows if r.map == s.name]
        if not rs:
            continue
        times = [t for r in rs for t in r.times]
        st = {k: statistics.median([v for r in rs for v in r.stages[k]]) for k in STAGES}
        sp = speeds[s.name]
        if sp["baseline"]:
            b_med = statistics.median(sp["baseline"])
            ratio = f"{b_med / statistics.median(sp['ours']):.1f}x"
            b_txt, bfix = f"{b_med:.2f}", f"{sp['baseline_fix50']} of {sp['baseline_n']}"
        else:
            b_txt = ratio = bfix = "-"
        out.append(f"| {s.name} | {sp['tiles']} | {s.width}x{round(s.width * 0.75)} | {statistics.median(times):.2f}"
                   f" | " + " | ".join(f"{st[k]:.2f}" for k in STAGES) + f" | {b_txt} | {ratio} | {bfix} |")
    out += ["", "### tilegen build (with feature caches)", "",
            "| map | source | tiles | tile px | build s | s / tile | peak RSS MB | measured |",
            "|---|---|---|---|---|---|---|---|"]
    for s in specs:
        b = builds[s.name]
        out.append(f"| {s.name} | {s.note} | {b.tiles} | {s.tile_size[0]}x{s.tile_size[1]} | {b.seconds:.1f} | "
                   f"{b.seconds / max(b.tiles, 1):.2f} | {b.peak_rss_mb:.0f} | {b.when}"
                   f"{' (cached)' if b.cached else ''} |")
    return "\n".join(out)


def record(text: str, note: str) -> None:
    """Replace the "accuracy" section of bench/RESULTS.md (created when missing)."""
    try:
        from bench.results_md import record_section
    except ModuleNotFoundError:  # run as a script: bench/ itself is on sys.path
        from results_md import record_section

    record_section("accuracy", f"{note}\n\n{text}")


def specs_run(specs: list[MapSpec], args: argparse.Namespace) -> list[MapSpec]:
    """The maps this run measures (``--maps`` filter)."""
    if not args.maps:
        return specs
    wanted = {m.strip() for m in args.maps.split(",")}
    return [s for s in specs if s.name in wanted]


def save_results(spec: MapSpec, build: BuildInfo, rows: list[Row], speed: dict[str, Any], when: str) -> None:
    from wildnav.atomic import write_json_atomic

    write_json_atomic(OUT / spec.name / "results.json", {
        "when": when, "spec": {"tile_size": list(spec.tile_size), "altitude_m": spec.altitude_m,
                               "width": spec.width, "photos": spec.photos},
        "build": {k: v for k, v in build.__dict__.items() if k != "cached"},
        "rows": [r.__dict__ | {"within": {str(k): v for k, v in r.within.items()}} for r in rows], "speed": speed,
    })


def load_results(spec: MapSpec) -> tuple[BuildInfo, list[Row], dict[str, Any], str] | None:
    path = OUT / spec.name / "results.json"
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    rows = [Row(**{**r, "within": {int(k): v for k, v in r["within"].items()}}) for r in d["rows"]]
    return BuildInfo(**d["build"], cached=True), rows, d["speed"], d["when"] + " (earlier run)"


def record_note(args: argparse.Namespace) -> str:
    command = " ".join([".venv/bin/python bench/bench_accuracy.py", *sys.argv[1:]])
    return (f"`{command}` (2 CPU threads, load average {os.getloadavg()[0]:.1f} on 2 cores when recorded; "
            f"{args.extractor}). See bench/bench_accuracy.py for how maps, photos and conditions are "
            "made. Fix rate and the <=N m shares are of all photos; wrong fixes are fixes (confident by "
            "definition) more than 50 m off. The shared rasters are smaller than one 1400x1200 tile, so they use "
            "small tiles and low-altitude photos (tile size in the table). Maps measured by earlier runs are "
            "merged in (see Measured).")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--extractor", default="aliked")
    ap.add_argument("--photos", type=int, default=8, help="photos per condition on the synthetic map")
    ap.add_argument("--raster-photos", type=int, default=4, help="photos per condition on each shared raster")
    ap.add_argument("--baseline-photos", type=int, default=2, help="photos per map through the original algorithm")
    ap.add_argument("--conditions", default=",".join(CONDITIONS), help="comma list of " + ", ".join(CONDITIONS))
    ap.add_argument("--quick", action="store_true", help="synthetic map only, 4 photos, mild + strong+bias")
    ap.add_argument("--no-rasters", action="store_true", help="skip ../shared/data/rasters")
    ap.add_argument("--maps", default="", help="comma list of map names to run (default: all)")
    ap.add_argument("--rebuild", action="store_true", help="build the maps again (measures build time and RSS)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-record", action="store_true", help="do not update bench/RESULTS.md")
    ap.add_argument("--no-merge", dest="merge", action="store_false",
                    help="report only the maps of this run (default: also maps measured by earlier runs)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    log.setLevel(logging.INFO)
    from wildnav.features import configure_threads
    from wildnav.world import generate_world

    configure_threads(args.threads)
    conditions = [c.strip() for c in args.conditions.split(",") if c.strip()]
    if args.quick:
        args.photos, args.no_rasters, args.baseline_photos = 4, True, 2
        conditions = ["mild", "strong+bias"]
    bad = [c for c in conditions if c not in CONDITIONS]
    if bad:
        ap.error(f"unknown condition(s) {bad}; choose from {list(CONDITIONS)}")
    OUT.mkdir(parents=True, exist_ok=True)
    world = OUT / "world_seed0.tif"
    if not world.is_file():
        generate_world(world, size_px=WORLD_PX, seed=0)
    specs = [MapSpec("synthetic", world, (1400, 1200), 120.0, 1024, args.photos, crs="EPSG:3067", gsd=0.15,
                     note=f"wildnav.world {WORLD_PX[0]}x{WORLD_PX[1]} px, 0.150 m/px")]
    if not args.no_rasters and SHARED_RASTERS.is_dir():
        for p in sorted(SHARED_RASTERS.glob("*.tif")):
            spec = raster_spec(p, args.raster_photos)
            if spec is not None:
                specs.append(spec)
    builds: dict[str, BuildInfo] = {}
    rows: list[Row] = []
    speeds: dict[str, dict[str, Any]] = {}
    when: dict[str, str] = {}
    failed: list[str] = []
    t_all = time.perf_counter()
    all_specs = list(specs)
    if args.merge:  # maps measured by earlier (or concurrent) runs with the same settings
        for spec in all_specs:
            cached = load_results(spec)
            if cached is not None and spec.name not in [s.name for s in specs_run(specs, args)]:
                builds[spec.name], r, speeds[spec.name], when[spec.name] = cached
                rows += r

    def report(final: bool) -> str:
        shown = [s for s in all_specs if s.name in speeds]
        text = tables(shown, builds, [r for r in rows if r.map in speeds], speeds, args.extractor)
        stamps = sorted({f"{k}: {v}" for k, v in when.items()})
        text += "\n\nMeasured: " + "; ".join(stamps)
        if failed:
            text += "\n\nFailed maps: " + "; ".join(failed)
        if not args.no_record:
            record(text, record_note(args))
        return text

    for spec in specs_run(specs, args):
        try:
            log.info("map %s: tiles %s, altitude %.2f m, photos %d px wide", spec.name, spec.tile_size,
                     spec.altitude_m, spec.width)
            builds[spec.name] = build_map_measured(spec, args.extractor, args.rebuild)
            r, sp = evaluate(spec, args.extractor, args.baseline_photos, conditions, args.seed)
            rows = [x for x in rows if x.map != spec.name] + r
            speeds[spec.name] = sp
            when[spec.name] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
            save_results(spec, builds[spec.name], r, sp, when[spec.name])
            report(final=False)
        except Exception as exc:  # keep going: one broken map must not hide the others
            log.exception("map %s failed: %s", spec.name, exc)
            failed.append(f"{spec.name}: {exc}")
    text = report(final=True)
    print(text)
    print(f"\n(total {time.perf_counter() - t_all:.0f} s)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
