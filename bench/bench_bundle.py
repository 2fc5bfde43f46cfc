"""Flight bundles (issue 12): bundle size vs the map folder, load time, and `wildnav run` on a bundle.

Run: ``.venv/bin/python bench/bench_bundle.py [--photos 6] [--no-big]`` (or ``python -m bench bundle``). It prints
a table and writes it into bench/RESULTS.md, section "bundle".

Maps are the scale benchmark's (bench/bench_scale.py, cached in bench/out/scale/ and shared with it):
``map40`` (54 real 1400x1200 tiles, 0.15 m/px, ALIKED caches) and ``map1000`` (1,000 distinct tiles: map40 in the
middle of a grid of the tiles and caches of the four real areas and of other generator worlds, each hard-linked
once from its own map). Both get their tile index (``tilegen index``), then ``tilegen pack --tiles none`` (and
``--tiles preview`` for map40), without the 54 MB of ONNX models that ``tilegen pack`` adds by default
(``--models none``), so the sizes are those of the map's own part. The map folder's size counts every file at its
own size, i.e. what a real map of that many tiles occupies.

`wildnav run` runs in a fresh process per measurement (``--photos`` simulated H20T photos at 1024x768 over the
map40 area, which map1000 holds at the same place): its peak RSS (VmHWM) and the median ``time_s`` per photo,
with ``--threads 1`` and ``--threads 2``. On map40 the results CSV of the bundle is compared with the one of the
map folder (every column but ``time_s``).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "bench" / "out" / "bundle"
CONF = "aliked"
PRECISION_ENV = "BENCH_BUNDLE_DESCRIPTOR_DTYPE"  # --descriptor-dtype, passed on to the `wildnav run` children


def set_precision(dtype: str | None) -> None:
    """Give the ALIKED configurations (every pyramid level) ``dtype`` caches (None: the registry's)."""
    from wildnav.features.registry import CONFS

    for conf in CONFS.values():
        if dtype and conf["model"] == "aliked":
            conf["descriptor_dtype"] = dtype


def _levels(root: Path) -> list[str]:
    """CONF and the pyramid levels of it the map records (what `tilegen pack --extractor aliked` packs)."""
    from wildnav.features.registry import feature_levels

    recorded = json.loads((root / "map.json").read_text()).get("features", {})
    return [c for c in feature_levels(CONF, fine=True) if c == CONF or c in recorded]


def _index_levels(root: Path, label: str) -> None:
    """Every level's tile index, as `tilegen build --features` writes them."""
    from tilegen.cli.index import build_map_index

    for conf in _levels(root):
        print(f"[{label}] index: {build_map_index(root, conf, progress=False)}", flush=True)


def _folder_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def _flight_bytes(root: Path) -> int:
    """What a flight needs of the map folder: manifest, attribution, the conf's caches and index (every level)."""
    keep = [root / "map.json", root / "map.csv", root / "ATTRIBUTION.txt"]
    return sum(p.stat().st_size for p in keep if p.is_file()) + sum(_folder_bytes(root / "features" / c)
                                                                    for c in _levels(root))


def run_probe(map_path: str, photos: str, threads: int, out_csv: str) -> None:
    """Child process: ``wildnav run`` in-process, then print peak RSS and timings as JSON."""
    from wildnav.cli import app

    set_precision(os.environ.get(PRECISION_ENV))
    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    try:
        app(["run", "--map", map_path, "--photos", photos, "--out", out_csv, "--threads", str(threads),
             "--no-progress", "--truth", str(Path(photos) / "truth.csv")], standalone_mode=False)
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise
    wall = time.perf_counter() - t0
    hwm = next(int(ln.split()[1]) / 1024.0 for ln in Path("/proc/self/status").read_text().splitlines()
               if ln.startswith("VmHWM:"))
    rows = list(csv.DictReader(io.StringIO(Path(out_csv).read_text())))
    times = [float(r["time_s"]) for r in rows]
    print(json.dumps({"peak_rss_mb": hwm, "s_per_photo": statistics.median(times), "wall_s": wall,
                      "fixes": sum(r["status"] == "fix" for r in rows), "photos": len(rows),
                      "load_avg": round((load0 + os.getloadavg()[0]) / 2, 1)}))


def measure_run(map_path: Path, photos: Path, threads: int, tag: str) -> dict[str, Any]:
    out_csv = OUT / f"run_{tag}_t{threads}.csv"
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "WILDNAV_NUM_THREADS": str(threads),
           "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, __file__, "--probe", str(map_path), str(photos), str(threads),
                          str(out_csv)], capture_output=True, text=True, env=env, check=False)
    if res.returncode != 0:
        raise SystemExit(f"wildnav run on {map_path} failed:\n{res.stderr[-3000:]}")
    out = json.loads(res.stdout.strip().splitlines()[-1])
    out["csv"] = out_csv
    return out


def _without_time(path: Path) -> list[list[str]]:
    rows = list(csv.reader(io.StringIO(path.read_text())))
    i = rows[0].index("time_s")
    return [r[:i] + r[i + 1:] for r in rows]


def _drop_absent_levels(folder: Any) -> None:
    """The assembled 1,000-tile map links only the base caches: forget the pyramid levels it copied from map40's
    manifest without their caches (else pack, rightly, refuses a map that records caches it lacks)."""
    manifest = folder.load()
    gone = [c for c in manifest.features if not folder.features_dir(c).is_dir()]
    if gone:
        for c in gone:
            del manifest.features[c]
        folder.save(manifest)
        print(f"[map1000] without the pyramid level(s) {', '.join(gone)} (not linked by the scale benchmark)")


def _tag(label: str) -> str:
    """The file tag of a map's runs: ``label``, plus ``-float16`` for the float16 rows."""
    dtype = os.environ.get(PRECISION_ENV)
    return label if dtype in (None, "", "int8") else f"{label}-{dtype}"


def compare_precisions(label: str) -> str:
    """One line comparing the map's `wildnav run` results (bundle, 2 threads) with float16 and int8 caches."""
    a, b = OUT / f"run_{label}-float16_t2.csv", OUT / f"run_{label}_t2.csv"
    if not (a.is_file() and b.is_file()):
        return ""
    ra, rb = (list(csv.DictReader(io.StringIO(p.read_text()))) for p in (a, b))
    both = [(x, y) for x, y in zip(ra, rb, strict=True) if x["status"] == y["status"] == "fix"]
    errs = [(float(x["error_m"]), float(y["error_m"])) for x, y in both if x.get("error_m") and y.get("error_m")]
    same = sum(x["status"] == y["status"] for x, y in zip(ra, rb, strict=True))
    med = (f"median error {statistics.median(e for e, _ in errs):.2f} -> {statistics.median(e for _, e in errs):.2f} "
           f"m, largest change {max(abs(e - f) for e, f in errs):.2f} m") if errs else "no errors to compare"
    return (f"- {label}, float16 -> int8 caches (the same keypoints; `wildnav run` on the bundle, 2 threads): "
            f"{sum(x['status'] == 'fix' for x in ra)} -> {sum(y['status'] == 'fix' for y in rb)} fixes of {len(ra)}, "
            f"same status for {same}; {med}")


def measure_map(label: str, map_dir: Path, photos: Path, *, previews: bool, compare: bool) -> dict[str, Any]:
    from tilegen.bundle import measure_load, pack

    _index_levels(map_dir, label)
    row: dict[str, Any] = {"map": label}
    man = json.loads((map_dir / "map.json").read_text())
    row["tiles"] = len(man["tiles"])
    row["map_bytes"] = _folder_bytes(map_dir)
    row["flight_bytes"] = _flight_bytes(map_dir)
    bundle = OUT / f"{label}.wnav"
    t0 = time.perf_counter()
    rep = pack(map_dir, bundle, extractors=[CONF], tiles="none", measure=False, models="none")
    row["pack_s"] = time.perf_counter() - t0
    row["bundle_bytes"] = rep.size_bytes
    row["per_km2"], row["per_tile"], row["area_km2"] = rep.per_km2, rep.per_tile, rep.info.area_km2
    row["load_s"] = min(measure_load(bundle, CONF)[0] for _ in range(3))
    print(f"[{label}] bundle {rep.size_bytes / 1e6:.1f} MB of {row['map_bytes'] / 1e6:.1f} MB, "
          f"load {row['load_s']:.2f} s", flush=True)
    if previews:
        pv = pack(map_dir, OUT / f"{label}-preview.wnav", extractors=[CONF], tiles="preview", measure=False,
                  models="none")
        row["preview_bundle_bytes"] = pv.size_bytes
    for threads in (1, 2):
        r = measure_run(bundle, photos, threads, _tag(label))
        row[f"rss_t{threads}"], row[f"spp_t{threads}"] = r["peak_rss_mb"], r["s_per_photo"]
        row[f"load_t{threads}"] = r.get("load_avg")
        row["fixes"], row["photos"] = r["fixes"], r["photos"]
        print(f"[{label}] run, {threads} thread(s): {r}", flush=True)
    if compare:
        ref = measure_run(map_dir, photos, 2, f"{_tag(label)}_folder")
        row["rss_folder_t2"], row["spp_folder_t2"] = ref["peak_rss_mb"], ref["s_per_photo"]
        row["same_results"] = _without_time(ref["csv"]) == _without_time(OUT / f"run_{_tag(label)}_t2.csv")
    return row


REAL_AREAS = Path(os.environ.get("WILDNAV_SHARED_DATA", ROOT.parent / "shared" / "data")) / "real" / "areas"


def measure_real(name: str) -> dict[str, Any] | None:
    """Size and load time of the bundle of a map built from a real orthophoto (``../shared/data``), or None."""
    from tilegen.build import build_map
    from tilegen.bundle import measure_load, pack

    src = REAL_AREAS / f"{name}.tif"
    if not src.is_file():
        print(f"[{name}] {src} not found: skipped", flush=True)
        return None
    map_dir = OUT / f"real-{name}"
    report = build_map([str(src)], map_dir, features=CONF, workers=1, resume=True)
    if not report.complete:
        raise SystemExit(f"the map of {src} is incomplete")
    _index_levels(map_dir, name)
    man = json.loads((map_dir / "map.json").read_text())
    bundle = OUT / f"real-{name}.wnav"
    t0 = time.perf_counter()
    rep = pack(map_dir, bundle, extractors=[CONF], tiles="none", measure=False, models="none")
    row = {"map": f"real: {name}", "tiles": len(man["tiles"]), "map_bytes": _folder_bytes(map_dir),
           "flight_bytes": _flight_bytes(map_dir), "pack_s": time.perf_counter() - t0,
           "bundle_bytes": rep.size_bytes, "per_km2": rep.per_km2, "per_tile": rep.per_tile,
           "area_km2": rep.info.area_km2, "load_s": min(measure_load(bundle, CONF)[0] for _ in range(3)),
           "levels": sorted(rep.info.extractors)}
    mission = pack(map_dir, OUT / f"real-{name}-mission.wnav", extractors=[CONF], tiles="none", measure=False,
                   flights=(MISSION_ALTITUDE_M, None))  # `tilegen pack --altitude 110-130`
    row["mission_bytes"], row["mission_levels"] = mission.size_bytes, sorted(mission.info.extractors)
    return row


MISSION_ALTITUDE_M = (110.0, 130.0)  # the mission bundle's heights: 120 m flights (the paper's), +-10 m


def _cell(r: dict[str, Any], threads: int) -> str:
    if f"rss_t{threads}" not in r:
        return "-"
    load = f" (load {r[f'load_t{threads}']})" if r.get(f"load_t{threads}") is not None else ""
    return f"{r[f'rss_t{threads}']:.0f} MB, {r[f'spp_t{threads}']:.2f} s{load}"


def format_table(rows: list[dict[str, Any]], note: str) -> str:
    mb = 1e6
    lines = [
        "| map | descriptors | tiles | map folder | flight part of it | bundle (`--tiles none`) | bundle / folder | "
        "per tile | "
        "per km² | pack | load | run, 1 thread: peak RSS, s/photo | run, 2 threads: peak RSS, s/photo | fixes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['map']} | {r.get('descriptors', 'float16')} | {r['tiles']} | {r['map_bytes'] / mb:.0f} MB | "
            f"{r['flight_bytes'] / mb:.0f} MB | "
            f"{r['bundle_bytes'] / mb:.1f} MB | **{r['bundle_bytes'] / r['map_bytes']:.1%}** | "
            f"{r['per_tile'] / 1e3:.0f} KB | {r['per_km2'] / mb:.0f} MB ({r['area_km2']:.2f} km²) | "
            f"{r['pack_s']:.1f} s | **{r['load_s']:.2f} s** | {_cell(r, 1)} | {_cell(r, 2)} | "
            + (f"{r['fixes']}/{r['photos']}" if "fixes" in r else "-") + " |")
    goals = []
    for r in rows:
        tile_mb = (r["map_bytes"] - r["flight_bytes"]) / r["tiles"] / mb
        need_mb = r["bundle_bytes"] / r["tiles"] * (1 / 0.15 - 1) / mb
        goals.append(f"- {r['map']} ({r.get('descriptors', 'float16')}): bundle "
                     f"{r['bundle_bytes'] / r['map_bytes']:.1%} of the folder (goal <= 15 %; "
                     f"its tile GeoTIFFs average {tile_mb:.1f} MB, the goal needs >= {need_mb:.1f} MB per tile)"
                     + (f" (levels {', '.join(r['levels'])}); packed for 110-130 m flights (`tilegen pack "
                        f"--altitude 110-130`: {', '.join(r['mission_levels'])}) {r['mission_bytes'] / mb:.1f} MB, "
                        f"**{r['mission_bytes'] / r['map_bytes']:.1%}**" if "mission_bytes" in r else "")
                     + (f"; preview bundle {r['preview_bundle_bytes'] / mb:.1f} MB "
                        f"({r['preview_bundle_bytes'] / r['map_bytes']:.1%})" if "preview_bundle_bytes" in r else "")
                     + (f"; results on the bundle == on the folder (all columns but time_s): {r['same_results']} "
                        f"(folder, 2 threads: {r['rss_folder_t2']:.0f} MB, {r['spp_folder_t2']:.2f} s/photo)"
                        if "same_results" in r else "")
                     + (f"; load {r['load_s']:.2f} s (goal <= 5 s), peak RSS {r['rss_t2']:.0f} MB with 2 threads "
                        "(goal <= 1.5 GB)" if r["tiles"] >= 1000 and "rss_t2" in r else ""))
    cmp = [c for c in (compare_precisions(k) for k in ("map40", "map1000")) if c]
    return "\n".join([*lines, "", *goals, *cmp, "", note])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", type=int, default=6, help="simulated photos per run")
    ap.add_argument("--no-big", action="store_true", help="skip the 1,000-tile map")
    ap.add_argument("--only", action="append", choices=["map40", "map1000", "map1000-copies", "real"],
                    help="measure only these rows (repeatable); the table also shows the rows saved by earlier runs")
    ap.add_argument("--no-record", action="store_true", help="do not update bench/RESULTS.md")
    ap.add_argument("--table-only", action="store_true", help="rewrite the table from the saved rows only")
    ap.add_argument("--descriptor-dtype", choices=["int4", "int8", "float16"], default=None,
                    help="cache precision of the maps built and measured (default: the registry's, int4); rows of "
                         "another precision are saved apart, as the 'before' of a precision change (a later run at "
                         "a lower precision converts the same maps' caches in place, without re-extraction)")
    ap.add_argument("--probe", nargs=4, metavar=("MAP", "PHOTOS", "THREADS", "CSV"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.probe:
        run_probe(args.probe[0], args.probe[1], int(args.probe[2]), args.probe[3])
        return 0
    from bench import bench_scale
    from bench.results_md import record_section
    from wildnav.features.registry import CONFS
    from wildnav.simulate import simulate_flight

    default_dtype = CONFS[CONF]["descriptor_dtype"]
    if args.descriptor_dtype:
        os.environ[PRECISION_ENV] = args.descriptor_dtype
        set_precision(args.descriptor_dtype)
    dtype = CONFS[CONF]["descriptor_dtype"]
    suffix = "" if dtype == default_dtype else f"-{dtype}"

    OUT.mkdir(parents=True, exist_ok=True)
    saved = OUT / "rows"
    saved.mkdir(exist_ok=True)
    only = set() if args.table_only else set(args.only or ["map40", "real"] + ([] if args.no_big else ["map1000"]))

    def keep(label: str, row: dict[str, Any] | None) -> None:
        if row is not None:
            row["when"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
            row["descriptors"] = dtype
            (saved / f"{label}{suffix}.json").write_text(json.dumps(row, indent=1, default=str))

    if only & {"map40", "map1000", "map1000-copies"}:
        real = bench_scale.build_real_map("map40", seed=11)
        photos = OUT / "photos"
        if not (photos / "truth.csv").is_file():
            simulate_flight(bench_scale.OUT / "world_map40.tif", photos, count=args.photos, altitude_m=120.0,
                            width=1024, seed=5)
        if "map40" in only:
            keep("map40", measure_map("map40", real.root, photos, previews=True, compare=True))
        if "map1000" in only:
            _, big, _ = bench_scale.build_all()
            _drop_absent_levels(big)
            keep("map1000", measure_map("map1000", big.root, photos, previews=False, compare=False))
        if "map1000-copies" in only:  # load time and memory only: every distractor is a copy of a map40 tile
            copies = bench_scale.assemble_big_map(real, [real] * 19, "map1000-copies")
            keep("map1000-copies", measure_map("map1000-copies", copies.root, photos, previews=False, compare=False))
    if "real" in only:
        for name in ("ontario-rural", "changhua-urban"):
            keep(f"real-{name}", measure_real(name))
    order = ["map40", "map1000", "map1000-copies", "real-ontario-rural", "real-changhua-urban"]
    keys = [f"{k}{sfx}" for k in order for sfx in ("-float16", "-int8", "")]
    rows = [json.loads((saved / f"{k}.json").read_text()) for k in keys if (saved / f"{k}.json").is_file()]
    when = sorted(r.get("when", "?") for r in rows)
    note = (f"Measured {when[0]} to {when[-1]} on {os.cpu_count()} CPU cores shared with other jobs (the load "
            "average during each run in brackets; the runs' times are upper bounds, see the scale and localize "
            "sections for unshared timings). `.venv/bin/python bench/bench_bundle.py` (real rows: "
            "`../shared/data/real/areas`, skipped when absent). Load = opening the .wnav file in place and loading "
            "its manifest and tile index (`build_localizer`, model loading excluded; best of 3). Peak RSS = VmHWM "
            "of a fresh `wildnav run --map NAME.wnav` process (torch and the ALIKED model included); s/photo = "
            "median `time_s` of the results. map1000's 946 distractor tiles are distinct real tiles (the real "
            "areas and other generator worlds, see the scale section), hard-linked once from their own maps and "
            "counted at full size in the folder's bytes. The bundle is the flight part of the "
            "folder plus a few KB (bundle.json, SHA256SUMS, ZIP headers); its share of the folder is set by how "
            "large the tile GeoTIFFs are: the caches deflate by only ~5 % (int8) to ~9 % (float16), so they are "
            "stored, for reads in place and the same bytes on every machine. The bundle and the flight part hold "
            "every pyramid level of aliked the map records (aliked-400) with its tile index, as `tilegen pack` "
            "packs them. Descriptors: float16 rows are the maps built with `--descriptor-dtype float16` (the format "
            "before int8); the int8 rows are the same maps after the int8 run converted their caches in place "
            "(`tilegen build` resuming: the same keypoints, no re-extraction) and rebuilt their indexes. With int8 "
            "caches the tile index (SQ8 codes of each tile's strongest 1,024 descriptors, one index per level) is "
            "about 40 % of the bundle; on real: ontario-rural, SQ4 codes would make both indexes 1.59 MB instead of "
            "2.82 MB (bundle 15.6 % of the folder) and PQ32 codes 1.23 MB (14.7 %), their ranking not measured. "
            "The int8 and float16 rows of 12:25-13:18 UTC were measured at load average 6-11 (uptime) on the 2 "
            "cores, pack and load times included. map1000 is not re-measured in these rows; its earlier row "
            "(float16, before the pyramid): 471 of "
            "1,964 MB (24.0 %), load 1.08 s, 912 MB peak RSS with 2 threads, 1.35 s/photo at load 7.9.")
    text = format_table(rows, note)
    print(text)
    if not args.no_record:
        record_section("bundle", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
