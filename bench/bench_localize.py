"""Localization benchmark: latency and accuracy of ``wildnav run`` vs the original algorithm, on 2 CPU threads.

``python -m bench localize`` (or ``python bench/bench_localize.py [--photos N] [--baseline N]``).

* A synthetic world (``wildnav.world``) and a map of 8 x 5 = 40 tiles of 1400 x 1200 px at 0.3 m/px with
  ALIKED caches (``tilegen.build.build_map``), built once under ``bench/out/localize/``.
* Photos: full-size DJI H20T frames (4056 x 3040, 82.9 deg) rendered at 100-140 m with a known pose,
  heading/tilt noise and photometric change, written as JPEG with EXIF + DJI XMP.
* Ours: :func:`wildnav.localize.localize_file` per photo (decode + metadata + views + extraction + ranking +
  LightGlue on the top 3 + homography + checks), no prior: a cold start for every photo.
* Baseline: :class:`wildnav.baseline.BaselineLocalizer` (re-extract and match every tile for every photo, same
  extractor, same map, same prepared photo), on the first ``--baseline`` photos.
* Growth with map size: the same photos ranked against the nearest 5 / 10 / 20 / 40 tiles, plus the ranking
  stage alone on synthetic stacks of 40 .. 2000 tiles.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch is imported (see wildnav/localize/__init__.py)

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "localize"))
OUT = ROOT / "bench" / "out" / "localize"
GSD = 0.3
TILE = (1400, 1200)
GRID = (8, 5)  # cols x rows of output tiles
LOAD0 = 0.0


def build_map_once() -> tuple[Path, Path]:
    from tilegen.build import build_map
    from wildnav.geo import LngLatBbox, to_lonlat
    from wildnav.world import generate_world

    OUT.mkdir(parents=True, exist_ok=True)
    step_x, step_y = TILE[0] * 0.75, TILE[1] * 0.75
    w_px = int(step_x * (GRID[0] - 1) + TILE[0])
    h_px = int(step_y * (GRID[1] - 1) + TILE[1])
    world = OUT / "world.tif"
    if not world.exists():
        print(f"generating a {w_px + 200} x {h_px + 200} px world ...", flush=True)
        generate_world(world, size_px=(w_px + 200, h_px + 200), gsd_m=GSD, seed=42, overviews=False)
    import rasterio

    with rasterio.open(world) as ds:
        t, crs = ds.transform, ds.crs.to_string()
    x0, y0 = t.c + 100 * GSD + 1.0, t.f - 100 * GSD - 1.0
    x1, y1 = x0 + (w_px - 8) * GSD, y0 - (h_px - 8) * GSD
    lon, lat = to_lonlat(crs, np.array([x0, x1, x0, x1]), np.array([y0, y0, y1, y1]))
    bbox = LngLatBbox(
        float(np.max(lon[[0, 2]])), float(np.max(lat[[2, 3]])), float(np.min(lon[[1, 3]])), float(np.min(lat[[0, 1]]))
    )
    map_dir = OUT / "map40"
    if not (map_dir / "map.json").exists():
        print("building the map with ALIKED caches ...", flush=True)
        t0 = time.perf_counter()
        build_map([str(world)], map_dir, bbox=bbox, gsd=GSD, tile_size=TILE, features="aliked", crs=crs)
        print(f"  built in {time.perf_counter() - t0:.0f} s", flush=True)
    return world, map_dir


def make_photos(world: Path, n: int, seed: int = 3) -> list[tuple[Path, tuple[float, float]]]:
    from localize_synth import Raster, render_view, truth_lonlat, write_dji_jpeg

    from wildnav.camera import CameraPose, camera_preset

    raster = Raster.open(world)
    cam = camera_preset("h20t")
    rng = np.random.default_rng(seed)
    folder = OUT / "photos"
    folder.mkdir(exist_ok=True)
    out = []
    for i in range(n):
        # every random draw happens whether or not the photo file exists (same poses on every run)
        e, nn = raster.xy(rng.uniform(0.1, 0.9), rng.uniform(0.12, 0.88))
        heading = rng.uniform(0, 360)
        pose = CameraPose(e, nn, rng.uniform(100, 140), heading, -90 + rng.uniform(-5, 5), rng.uniform(-3, 3))
        brightness, gamma, heading_noise = rng.uniform(0.85, 1.15), rng.uniform(0.85, 1.15), rng.normal(0, 3)
        path = folder / f"DJI_{i:04d}.JPG"
        truth = truth_lonlat(raster, pose)
        if not path.exists():
            img = render_view(raster, cam, pose, brightness=brightness, gamma=gamma)
            noisy = CameraPose(e, nn, pose.altitude_m, heading + heading_noise, pose.pitch_deg, pose.roll_deg)
            write_dji_jpeg(path, img, cam, noisy, when=f"2024:05:01 10:{i // 60:02d}:{i % 60:02d}")
        out.append((path, truth))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description="localization benchmark")
    ap.add_argument("--photos", type=int, default=8)
    ap.add_argument("--baseline", type=int, default=1, help="photos measured with the original algorithm")
    ap.add_argument("--growth", type=int, default=3, help="photos used for the growth-with-tiles table (0: none)")
    ap.add_argument("--baseline-tiles", type=int, default=0, help="measure the baseline on this many tiles (0: all)")
    ap.add_argument("--tag", default="all", help="suffix of the results file (runs in parallel)")
    args = ap.parse_args()

    from wildnav.baseline import BaselineLocalizer
    from wildnav.features import configure_threads
    from wildnav.geo import distance_m
    from wildnav.localize import localize_file, single_localizer
    from wildnav.localize.ranking import mutual_nn_counts
    from wildnav.metadata import read_photo_metadata

    configure_threads(2)
    world, map_dir = build_map_once()
    photos = make_photos(world, args.photos)
    t0 = time.perf_counter()
    loc = single_localizer(map_dir, "aliked")
    load_s = time.perf_counter() - t0
    localize_file(loc, photos[0][0])  # warm-up (first LightGlue call builds its graph)
    global LOAD0
    LOAD0 = os.getloadavg()[0]

    def err(r, truth) -> float | None:
        if not r.is_fix:
            return None
        return distance_m(r.longitude, r.latitude, truth[0], truth[1])

    times, cpu, errors, fixes, stages, verified = [], [], [], 0, [], []
    for path, truth in photos:
        c0 = time.process_time()
        r = localize_file(loc, path)
        cpu.append(time.process_time() - c0)
        if "stage_s" in r.extra:
            stages.append(r.extra["stage_s"])
            verified.append(f"{r.extra.get('verified_tiles', 0)} ({r.extra.get('full_matcher_tiles', 0)} LightGlue)")
        times.append(r.time_s)
        e = err(r, truth)
        fixes += r.is_fix
        if e is not None:
            errors.append(e)
        print(f"  {path.name}: {r.status} err={e if e is None else round(e, 2)} m  {r.time_s:.2f} s", flush=True)
    views = loc.plan_views(np.zeros((3040, 4056, 3), np.uint8), read_photo_metadata(photos[0][0]))
    work_sizes = views[0].image.shape[1::-1]

    rows = [
        ("tiles", str(len(loc.tiles))),
        ("photos", str(len(photos))),
        ("map load (caches + index), s", f"{load_s:.2f}"),
        ("photo working size (px)", f"{work_sizes[0]}x{work_sizes[1]} (from 4056x3040)"),
        ("ours: median s/photo (end to end)", f"{statistics.median(times):.2f}"),
        ("ours: p90 s/photo", f"{np.percentile(times, 90):.2f}"),
        ("ours: median CPU s/photo (process time, all threads)", f"{statistics.median(cpu):.2f}"),
        ("ours: fixes", f"{fixes}/{len(photos)}"),
        (
            "ours: median / max error of fixes, m",
            f"{statistics.median(errors):.2f} / {max(errors):.2f}" if errors else "-",
        ),
    ]
    if stages:
        parts = ", ".join(f"{k} {statistics.median(s[k] for s in stages):.2f}" for k in stages[0])
        rows.append(("ours: median wall s per stage (photos with features)", parts))
        rows.append(("ours: tiles verified per photo (of them with LightGlue; the rest by the fast path)",
                     ", ".join(map(str, verified))))
    rows.append(("OMP_WAIT_POLICY", os.environ.get("OMP_WAIT_POLICY", "(unset)")))
    rows.append(("machine load average (1 min) at the start of timing", f"{LOAD0:.1f} on {os.cpu_count()} cores"))

    if args.baseline > 0:
        from wildnav.geo import from_lonlat as _fl

        b_times, o_times, b_err, b_cpu, o_cpu = [], [], [], [], []
        n_all = len(loc.tiles)
        for path, truth in photos[: args.baseline]:
            subset = None
            if 0 < args.baseline_tiles < n_all:  # the truth's tile and its nearest neighbours
                x, y = _fl(loc.manifest.crs, truth[0], truth[1])

                def dist(tid: str, x: float = float(x), y: float = float(y)) -> float:
                    left, bottom, right, top = loc.tiles[tid].bounds()
                    return ((left + right) / 2 - x) ** 2 + ((bottom + top) / 2 - y) ** 2

                subset = sorted(loc.tiles, key=dist)[: args.baseline_tiles]
            base = BaselineLocalizer(loc, subset)
            c0 = time.process_time()
            rb = base.localize(path)
            scale = n_all / rb.extra["tiles_processed"]  # the baseline's cost is per tile: extrapolate
            rb.time_s *= scale
            b_cpu.append((time.process_time() - c0) * scale)
            b_times.append(rb.time_s)
            c0 = time.process_time()
            o_times.append(localize_file(loc, path).time_s)
            o_cpu.append(time.process_time() - c0)
            eb = err(rb, truth)
            b_err.append(eb)
            print(f"  baseline {path.name}: {rb.status} err={eb} {rb.time_s:.1f} s", flush=True)
        speed = statistics.median(b_times) / statistics.median(o_times)
        rows += [
            (
                f"baseline: median s/photo ({len(b_times)} photos; measured on {args.baseline_tiles or n_all} "
                f"tiles, x {n_all / (args.baseline_tiles or n_all):.1f} for {n_all})",
                f"{statistics.median(b_times):.1f}",
            ),
            ("baseline: median CPU s/photo", f"{statistics.median(b_cpu):.1f}"),
            ("ours on the same photos, median s", f"{statistics.median(o_times):.2f}"),
            ("speed-up (median baseline / median ours), wall", f"{speed:.0f}x"),
            ("speed-up, CPU seconds", f"{statistics.median(b_cpu) / statistics.median(o_cpu):.0f}x"),
            ("baseline errors, m", ", ".join("-" if e is None else f"{e:.1f}" for e in b_err)),
        ]

    if args.growth <= 0:
        rows.append(("machine load average (1 min) at the end", f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"))
        lines = ["| measure | value |", "|---|---|", *[f"| {a} | {b} |" for a, b in rows]]
        print("\n".join(lines))
        (OUT / f"results_{args.tag}.md").write_text("\n".join(lines) + "\n")
        return 0
    # growth with the number of candidate tiles: the nearest k tiles to the truth
    from wildnav.geo import from_lonlat

    centres = {}
    for tid, t in loc.tiles.items():
        left, bottom, right, top = t.bounds()
        centres[tid] = ((left + right) / 2, (bottom + top) / 2)
    growth = []
    sub = photos[: min(args.growth, len(photos))]
    for k in (5, 10, 20):
        ts, es, fx = [], [], 0
        for path, truth in sub:
            x, y = from_lonlat(loc.manifest.crs, truth[0], truth[1])
            near = sorted(centres, key=lambda tid: (centres[tid][0] - x) ** 2 + (centres[tid][1] - y) ** 2)[:k]
            orig = loc.candidate_tiles
            loc.candidate_tiles = lambda prior=None, near=near: near  # type: ignore[method-assign]
            try:
                r = localize_file(loc, path)
            finally:
                loc.candidate_tiles = orig  # type: ignore[method-assign]
            ts.append(r.time_s)
            fx += r.is_fix
            if (e := err(r, truth)) is not None:
                es.append(e)
        growth.append((k, statistics.median(ts), fx, len(sub), statistics.median(es) if es else float("nan")))

    rank_rows = []
    rng = np.random.default_rng(0)
    photo_desc = rng.normal(size=(1024, 128)).astype(np.float32)
    photo_desc /= np.linalg.norm(photo_desc, axis=1, keepdims=True)
    for n_tiles in (40, 200, 1000):
        stack = rng.normal(size=(n_tiles, 1024, 128)).astype(np.float32)
        stack /= np.linalg.norm(stack, axis=2, keepdims=True)
        t0 = time.perf_counter()
        mutual_nn_counts(photo_desc, stack)
        rank_rows.append((n_tiles, time.perf_counter() - t0))
        del stack

    load = os.getloadavg()[0]
    rows.append(("machine load average (1 min) at the end", f"{load:.1f} on {os.cpu_count()} cores"))
    lines = ["| measure | value |", "|---|---|", *[f"| {a} | {b} |" for a, b in rows]]
    lines += ["", "| candidate tiles | median s/photo | fixes | median error m |", "|---|---|---|---|"]
    lines += [f"| {k} | {t:.2f} | {f}/{n} | {e:.2f} |" for k, t, f, n, e in growth]
    lines += ["", "| tiles ranked (1024 desc each, 1024 photo desc) | ranking s |", "|---|---|"]
    lines += [f"| {n} | {t:.3f} |" for n, t in rank_rows]
    text = "\n".join(lines)
    print(text)
    (OUT / f"results_{args.tag}.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
