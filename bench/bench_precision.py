"""Cache descriptor precision (a higher one against a lower: int8 vs int4, float16 vs int8) on real imagery: the
matches, and `wildnav run`'s fixes.

Run: ``.venv/bin/python bench/bench_precision.py [--precisions int8,int4] [--areas ontario-rural] [--conditions
native,fine,degraded,cross] [--extractors aliked]`` (or ``python -m bench precision``). It prints two tables and
writes them into bench/RESULTS.md, section "precision" (``--precisions float16,int8``, the first comparison) or
"precision HIGH -> LOW".

The maps, views and degraded rasters are the real-imagery benchmark's (bench/bench_real.py), read from
``--source`` (default ``bench/out/real``) and never written: each map the plan needs is copied twice under
``bench/out/precision/``, once kept as it is (its caches must be at the higher precision: the maps bench_real
built before the lower one became a default) and once converted to the lower one by ``tilegen features``
(:func:`wildnav.features.mapjob.compute_map_features`, no re-extraction: the same keypoints, the descriptors
re-encoded) with its tile index rebuilt. int4 applies to ALIKED only (the registry's choice). Then:

* **descriptors**: the 10 most valid real tiles of the area's native map, each against a warped copy of itself (rotation
  20 deg, scale 0.8, perspective, brightness): the copy's float32 descriptors rounded each way (as extraction
  rounds them: int8 for int4), the tile's cached ones and their lower encoding; per precision the nearest tile
  descriptor of every copy descriptor, the mutual nearest neighbours (MNN) with Lowe ratio 0.9 and LightGlue's
  matches, with how many are correct (the true homography, 3 px), and the share of the higher's that the lower
  keeps;
* **end to end**: ``bench_real.run_real`` (what `wildnav run` runs: tile index, pyramid levels) in one process
  per precision over the two copies, with the registry's configurations set to that precision; inliers are
  the localizer's homography inliers per photo.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench import bench_real  # noqa: E402

OUT = ROOT / "bench" / "out" / "precision"
DTYPES = ["int8", "int4"]  # (higher, lower): --precisions
DEFAULT_MODELS = ("aliked", "disk", "sift")
MODELS = {"int4": ("aliked",)}  # the models a precision is measured for (else DEFAULT_MODELS)


def set_precision(dtype: str) -> None:
    """Give every registry configuration of the measured models ``dtype`` caches (before any extractor loads)."""
    from wildnav.features.registry import CONFS

    for conf in CONFS.values():
        if conf["model"] in MODELS.get(dtype, DEFAULT_MODELS):
            conf["descriptor_dtype"] = dtype


def _plan_maps(tree: Path, areas: list[str], conditions: list[str]) -> list[Path]:
    """The map folders (relative to ``tree``) the plan reads; makes the degraded rasters in ``tree`` if needed."""
    bench_real.OUT = tree
    found = bench_real.areas_available()
    maps: list[Path] = []
    for area, cond, _ in bench_real._plan(areas, conditions, ["aliked"]):
        if cond == "cross":
            cross = bench_real.REAL / "cross-acquisition"
            for label, tif in (("dop", "map_dop.tif"), ("xdop", "map_xdop_other_acquisition.tif")):
                maps.append(bench_real.MapSpec("cross-acquisition", label, cross / tif).folder)
        else:
            maps.append(bench_real._map_for(area, cond, found[area]).folder)
    return [m.relative_to(tree) for m in dict.fromkeys(maps)]


def _source_map(source: Path, rel: Path) -> Path:
    """``source/rel``, or else the newest complete map of the same area and label (bench_real keys its folders by
    the source raster's size and mtime: a re-copied data folder changes the keys, not the maps)."""
    if (source / rel / "bench_build.json").is_file():
        return source / rel
    label = rel.name.rsplit("-", 1)[0]
    done = [p for p in (source / rel.parent).glob(f"{label}-*") if (p / "bench_build.json").is_file()
            and "aliked" in json.loads((p / "bench_build.json").read_text()).get("features_s", {})]
    if not done:
        raise FileNotFoundError(f"{source / rel} is missing: run bench/bench_real.py first to build it")
    return max(done, key=lambda p: (p / "bench_build.json").stat().st_mtime)


def prepare(source: Path, areas: list[str], conditions: list[str], views: int) -> None:
    """Copy the maps the plan needs (and the views and degraded rasters) from ``source`` into the higher precision's
    tree, then that tree into the lower one's, whose caches are converted and indexes rebuilt (in a child process)."""
    f16, i8 = OUT / DTYPES[0], OUT / DTYPES[1]
    for sub in ("views", "degraded"):
        if not (f16 / sub).is_dir() and (source / sub).is_dir():
            shutil.copytree(source / sub, f16 / sub, symlinks=False)
    maps = _plan_maps(f16, areas, conditions)
    for m in maps:
        if not (f16 / m / "map.json").is_file():
            src = _source_map(source, m)
            shutil.rmtree(f16 / m, ignore_errors=True)
            shutil.copytree(src, f16 / m, symlinks=False)
            print(f"[{DTYPES[0]}] {m} <- {src}", flush=True)
    for area in areas:  # render (once) the views the runs use, so both trees hold the same ones
        bench_real.ensure_views(area, bench_real.areas_available()[area], "main", views)
    for sub in ("views", "degraded"):
        if (f16 / sub).is_dir():
            shutil.copytree(f16 / sub, i8 / sub, symlinks=False, dirs_exist_ok=True)
    for m in maps:
        if not (i8 / m / "map.json").is_file():
            shutil.rmtree(i8 / m, ignore_errors=True)
            shutil.copytree(f16 / m, i8 / m, symlinks=False)
    subprocess.run([sys.executable, __file__, "--precisions", ",".join(DTYPES), "--models",
                    ",".join(MODELS.get(DTYPES[1], ())), "--convert",
                    *[str(i8 / m) for m in maps]], check=True,
                   env={**os.environ, "PYTHONPATH": str(ROOT)})


def convert(map_dirs: list[str]) -> None:
    """Child: convert each map's caches of every configuration it holds to the lower precision, rebuild the
    indexes it had."""
    from tilegen.cli.index import build_map_index
    from wildnav.features import get_extractor
    from wildnav.features.mapjob import compute_map_features
    from wildnav.features.registry import CONFS
    from wildnav.index import index_paths
    from wildnav.mapformat import load_map

    set_precision(DTYPES[1])
    for d in map_dirs:
        folder, manifest = load_map(d)
        for conf in sorted(p.name for p in (folder.root / "features").iterdir() if p.is_dir()):
            if conf not in CONFS or CONFS[conf]["model"] not in MODELS.get(DTYPES[1], DEFAULT_MODELS):
                continue
            t0 = time.perf_counter()
            rep = compute_map_features(folder, manifest, get_extractor(conf))
            if rep.converted:
                had_index = index_paths(folder, conf)[0].is_file()
                note = build_map_index(folder.root, conf, progress=False) if had_index else "no index"
                print(f"[{DTYPES[1]}] {Path(d).name} {conf}: {len(rep.converted)} converted, "
                      f"{len(rep.computed)} computed in {time.perf_counter() - t0:.1f} s; {note}", flush=True)
            manifest = folder.load()


def run_child(dtype: str, areas: list[str], conditions: list[str], extractors: list[str], views: int,
              out_json: Path) -> None:
    """Child: ``run_real`` over the ``dtype`` tree; every row's photos as JSON."""
    set_precision(dtype)
    bench_real.OUT = OUT / dtype
    from wildnav.features import configure_threads

    configure_threads(2)
    t0, load0 = time.perf_counter(), os.getloadavg()[0]
    rows = bench_real.run_real(None, areas=areas, conditions=conditions, views=views, extractors=extractors,
                               on_row=lambda r: print(f"[{dtype}] {r.area} {r.condition} {r.extractor}: "
                                                      f"{r.summary()['fixes']}/{len(r.photos)} fixes", flush=True))
    out_json.write_text(json.dumps({"args": [areas, conditions, extractors, views],
                                    "seconds": time.perf_counter() - t0, "load": [load0, os.getloadavg()[0]],
                                    "rows": [{"area": r.area, "condition": r.condition, "extractor": r.extractor,
                                              "map": r.map, "photos": r.photos} for r in rows]}, default=str))


# ------------------------------------------------------------------------------------------------ descriptors
def _mnn(a: np.ndarray, b: np.ndarray, ratio: float = 0.9) -> set[tuple[int, int]]:
    """Mutual nearest neighbours of unit descriptors passing Lowe's ratio test."""
    sim = a @ b.T
    nn = sim.argmax(1)
    back = sim.argmax(0)
    top2 = -np.partition(-sim, 1, axis=1)[:, :2]
    dist = np.sqrt(np.maximum(2 - 2 * top2, 0))
    keep = (back[nn] == np.arange(len(a))) & (dist[:, 0] < ratio * dist[:, 1])
    return {(int(i), int(nn[i])) for i in np.nonzero(keep)[0]}


def _correct(pairs: set[tuple[int, int]], warped_kp: np.ndarray, tile_kp: np.ndarray, h: np.ndarray,
             tol_px: float = 3.0) -> set[tuple[int, int]]:
    """The pairs (warped index, tile index) whose tile keypoint, mapped by the true homography, lands within
    ``tol_px`` of the warped keypoint (keypoints are corner-origin, the homography pixel-centre)."""
    if not pairs:
        return set()
    idx = np.array(sorted(pairs))
    t = np.c_[tile_kp[idx[:, 1]] - 0.5, np.ones(len(idx))] @ h.T
    err = np.linalg.norm(t[:, :2] / t[:, 2:] + 0.5 - warped_kp[idx[:, 0]], axis=1)
    return {tuple(map(int, ij)) for ij in idx[err < tol_px]}


def descriptor_level(area: str, tiles: int = 10, conf: str = "aliked") -> dict[str, Any]:
    """Each of ``tiles`` real tiles (native map) against a warped copy of itself (rotation 20 deg, scale 0.8,
    perspective, brightness change): nearest neighbours, MNN+ratio and LightGlue matches, and which of them are
    correct (true homography, 3 px), with the tile's cached descriptors (higher precision) and their lower
    encoding (the warped copy's float32 descriptors rounded as extraction rounds them)."""
    from wildnav.features import get_extractor
    from wildnav.features.base import Features
    from wildnav.features.cache import load_cache_file, read_tile_image, read_tile_mask
    from wildnav.features.precision import extraction_precision, round_descriptors
    from wildnav.features.synthetic import warp_homography, warped_copy
    from wildnav.mapformat import load_map

    hi, lo = DTYPES
    set_precision(hi)
    bench_real.OUT = OUT / hi
    source = bench_real.areas_available()[area]
    folder, manifest = load_map(bench_real._map_for(area, "native", source).folder)
    raw = get_extractor(conf, overrides={"descriptor_dtype": "float32"})
    matcher = get_extractor(conf).matcher()
    agg: dict[str, list[float]] = {}
    full = sorted(manifest.tiles, key=lambda t: (-round(t.valid_fraction, 2), t.id))[:tiles]  # the most valid
    for tile in full:
        image, _ = read_tile_image(folder, tile)
        h = warp_homography(image.shape[1], image.shape[0], angle_deg=20.0, scale=0.8, perspective=1e-4)
        warped = raw.extract(warped_copy(image, h, gain=1.2, bias=10.0))
        if conf == "aliked":  # the map's own cache (higher precision)
            t16, _ = load_cache_file(folder.cache_path("aliked", tile.id))
        else:  # the map has no cache of it: what a cache of the higher precision would hold
            t16 = raw.extract(image, mask=read_tile_mask(folder, tile) if tile.valid_fraction < 1 else None)
            t16 = Features(t16.keypoints, t16.scores, round_descriptors(t16.descriptors, hi), t16.image_size)
        got: dict[str, dict[str, Any]] = {}
        for dtype in DTYPES:
            pf = Features(warped.keypoints, warped.scores,
                          round_descriptors(warped.descriptors, extraction_precision(dtype)), warped.image_size)
            tf = Features(t16.keypoints, t16.scores, round_descriptors(t16.descriptors, dtype), t16.image_size)
            lg = {(int(i), int(j)) for i, j in matcher.match(pf, tf).indices}
            mnn = _mnn(pf.descriptors, tf.descriptors)
            got[dtype] = {"nn": (pf.descriptors @ tf.descriptors.T).argmax(1), "mnn": mnn, "lg": lg,
                          "mnn_ok": _correct(mnn, warped.keypoints, t16.keypoints, h),
                          "lg_ok": _correct(lg, warped.keypoints, t16.keypoints, h)}
        a, b = got[hi], got[lo]
        row = {"nn_same": float((a["nn"] == b["nn"]).mean())}
        for k in ("mnn", "lg", "mnn_ok", "lg_ok"):
            row[f"{k}_16"], row[f"{k}_8"] = len(a[k]), len(b[k])
            row[f"{k}_kept"] = len(a[k] & b[k]) / max(len(a[k]), 1)
        for k, v in row.items():
            agg.setdefault(k, []).append(v)
    return {"area": area if conf == "aliked" else f"{area} ({conf})", "pairs": len(full), **agg}


# ------------------------------------------------------------------------------------------------ tables
def _stats(photos: list[dict[str, Any]]) -> tuple[int, float | None, int]:
    errs = [p["error_m"] for p in photos if p["status"] == "fix" and p["error_m"] is not None]
    return len(errs), (statistics.median(errs) if errs else None), sum(e <= 10 for e in errs)


def format_tables(desc: list[dict[str, Any]], runs: dict[str, dict[str, Any]]) -> str:
    m = statistics.mean
    hi, lo = DTYPES
    lines = [f"| area | tiles | same nearest neighbour | MNN+ratio 0.9: {hi} -> {lo} (correct) | {hi}'s kept | "
             f"matcher (LightGlue; sift: its MNN, ratio 0.8): {hi} -> {lo} (correct) | "
             f"{hi}'s kept (of the correct) |",
             "|---|---|---|---|---|---|---|"]
    for d in desc:
        if d["pairs"]:
            lines.append(f"| {d['area']} | {d['pairs']} | {m(d['nn_same']):.1%} | {m(d['mnn_16']):.0f} "
                         f"({m(d['mnn_ok_16']):.0f}) -> {m(d['mnn_8']):.0f} ({m(d['mnn_ok_8']):.0f}) | "
                         f"{m(d['mnn_kept']):.1%} | {m(d['lg_16']):.0f} ({m(d['lg_ok_16']):.0f}) -> {m(d['lg_8']):.0f} "
                         f"({m(d['lg_ok_8']):.0f}) | {m(d['lg_kept']):.1%} ({m(d['lg_ok_kept']):.1%}) |")
    lines += ["", f"| area | condition | extractor | map | views | fixes {hi} / {lo} | <=10 m {hi} / {lo} | "
              f"median error m {hi} / {lo} | mean inliers {hi} / {lo} | same status | largest error change "
              "(fixed by both) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    a, b = runs[hi]["rows"], runs[lo]["rows"]
    for ra, rb in zip(a, b, strict=True):
        fa, ma, ta = _stats(ra["photos"])
        fb, mb, tb = _stats(rb["photos"])
        same = sum(x["status"] == y["status"] for x, y in zip(ra["photos"], rb["photos"], strict=True))
        both = [abs(x["error_m"] - y["error_m"]) for x, y in zip(ra["photos"], rb["photos"], strict=True)
                if x["status"] == y["status"] == "fix" and x["error_m"] is not None and y["error_m"] is not None]
        med = f"{ma:.2f} / {mb:.2f}" if ma is not None and mb is not None else "-"
        largest = f"{max(both):.2f} m" if both else "-"
        inl = [statistics.mean([x.get("inliers") or 0 for x in r["photos"]]) for r in (ra, rb)]
        lines.append(f"| {ra['area']} | {ra['condition']} | {ra['extractor']} | {ra['map']} | {len(ra['photos'])} | "
                     f"{fa} / {fb} | {ta} / {tb} | {med} | {inl[0]:.0f} / {inl[1]:.0f} | {same}/{len(ra['photos'])} | "
                     f"{largest} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--precisions", default=",".join(DTYPES),
                    help="HIGH,LOW: the precision the source maps hold and the one they are converted to")
    ap.add_argument("--models", default="",
                    help="models converted to LOW, comma list (default: aliked for int4, else aliked, disk, sift)")
    ap.add_argument("--areas", default="ontario-rural")
    ap.add_argument("--conditions", default="native,fine,degraded,cross")
    ap.add_argument("--extractors", default="aliked", help="comma list; the first runs every condition")
    ap.add_argument("--views", type=int, default=bench_real.DEFAULT_VIEWS)
    ap.add_argument("--source", type=Path, default=ROOT / "bench" / "out" / "real",
                    help="the real benchmark's output folder to copy maps and views from (read only)")
    ap.add_argument("--no-record", action="store_true", help="do not update bench/RESULTS.md")
    ap.add_argument("--descriptor-extractors", default="aliked",
                    help="comma list for the descriptor-level table (others than aliked: tile features extracted here)")
    ap.add_argument("--descriptor-tiles", type=int, default=10, help="tiles per extra extractor of that table")
    ap.add_argument("--remark", default="", help="a paragraph added to the note recorded in bench/RESULTS.md")
    ap.add_argument("--rerun", action="store_true",
                    help="localize again (default: reuse bench/out/precision/run-*.json of the same options)")
    ap.add_argument("--convert", nargs="+", help=argparse.SUPPRESS)
    ap.add_argument("--child", nargs=2, metavar=("DTYPE", "JSON"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    global OUT
    DTYPES[:] = [p for p in args.precisions.split(",") if p]
    if len(DTYPES) != 2 or DTYPES[0] == DTYPES[1]:
        ap.error("--precisions takes two different precisions, HIGH,LOW")
    if args.models:
        MODELS[DTYPES[1]] = tuple(m for m in args.models.split(",") if m)
    OUT = OUT / "-".join(DTYPES + ([args.models.replace(",", "+")] if args.models else []))
    if args.convert:
        convert(args.convert)
        return 0
    if not (bench_real.REAL / "areas").is_dir():
        print(f"bench precision: skipped, no real data at {bench_real.REAL}")
        return 0
    areas = [a for a in args.areas.split(",") if a]
    conditions = [c for c in args.conditions.split(",") if c]
    extractors = [e for e in args.extractors.split(",") if e]
    if args.child:
        run_child(args.child[0], areas, conditions, extractors, args.views, Path(args.child[1]))
        return 0
    OUT.mkdir(parents=True, exist_ok=True)
    try:
        prepare(args.source.resolve(), areas, conditions, args.views)
    except FileNotFoundError as exc:
        print(f"bench precision: skipped, {exc}")
        return 0
    desc_json = OUT / "descriptors.json"
    saved = json.loads(desc_json.read_text()) if desc_json.is_file() and not args.rerun else {}
    desc = [saved.get(a) or descriptor_level(a) for a in areas]
    for conf in [c for c in args.descriptor_extractors.split(",") if c and c != "aliked"]:
        desc += [saved.get(f"{a} ({conf})") or descriptor_level(a, args.descriptor_tiles, conf) for a in areas]
    desc_json.write_text(json.dumps({**saved, **{d["area"]: d for d in desc}}))
    runs = {}
    for dtype in DTYPES:
        out_json = OUT / f"run-{dtype}.json"
        if (not args.rerun and out_json.is_file()
                and json.loads(out_json.read_text()).get("args") == [areas, conditions, extractors, args.views]):
            runs[dtype] = json.loads(out_json.read_text())
            continue
        cmd = [sys.executable, __file__, "--precisions", args.precisions, "--models", args.models, "--child", dtype,
               str(out_json), "--areas",
               args.areas, "--conditions",
               args.conditions, "--extractors", args.extractors, "--views", str(args.views)]
        subprocess.run(cmd, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
        runs[dtype] = json.loads(out_json.read_text())
    text = format_tables(desc, runs)
    runs_note = "; ".join(f"{d} run {runs[d]['seconds']:.0f} s at load average {runs[d]['load'][0]:.1f}-"
                          f"{runs[d]['load'][1]:.1f}" for d in DTYPES)
    hi, lo = DTYPES
    note = (f"`.venv/bin/python bench/bench_precision.py --precisions {args.precisions} --areas {args.areas} "
            f"--conditions {args.conditions} "
            f"--extractors {args.extractors} --descriptor-extractors {args.descriptor_extractors} --descriptor-tiles "
            f"{args.descriptor_tiles}` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, on "
            f"{os.cpu_count()} shared cores; {runs_note}). The maps, views and degraded rasters are bench_real's "
            f"(copied from bench/out/real, never written there). Each map is copied twice: one copy keeps its "
            f"{hi} caches, the other is converted to {lo} by `tilegen features` (the "
            "same keypoints, the descriptors re-encoded, no re-extraction) and gets its tile indexes rebuilt.\n\n"
            "- **Descriptors** (first table): the 10 most valid tiles of the native map, each matched against a "
            "warped copy of itself (rotation 20 deg, scale 0.8, perspective, brightness). The copy's float32 "
            "descriptors are rounded each way, as extraction rounds them. Per precision: the nearest tile "
            "descriptor of every copy descriptor, mutual nearest neighbours with Lowe ratio 0.9, and LightGlue's "
            f"matches, with how many are correct (true homography, 3 px) and the share of {hi}'s matches that "
            f"{lo} keeps (means per tile). Other extractors than aliked: `--descriptor-tiles` tiles, whose {hi} "
            "features are extracted here (the native map caches aliked only).\n"
            "- **End to end** (second table): `bench_real.run_real` (what `wildnav run` runs: tile index, pyramid "
            "levels) over each copy, in one process per precision. Inliers are the localizer's homography inliers "
            "per photo. Errors are to the simulated truth (cross: to truth.csv).")
    print(text)
    if not args.no_record:
        from bench.results_md import record_section

        section = "precision" if DTYPES == ["float16", "int8"] else f"precision {hi} -> {lo}"
        section += f" ({args.models})" if args.models else ""
        record_section(section, f"{note}\n\n{text}" + (f"\n\n{args.remark}" if args.remark else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
