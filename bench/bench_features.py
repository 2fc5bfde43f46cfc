"""Local features (issue 3): extraction time per 1400x1200 tile, keypoints, cache size, matching quality.

Run: ``.venv/bin/python bench/bench_features.py [--threads 2] [--extractors aliked,disk,sift,superpoint]
[--no-record]``. It prints a table and writes it into bench/RESULTS.md, section "features".

The tile is a 1400x1200 crop of the real orthophoto ``../shared/data/rasters/5b90f92da0d7280005fab355_4310.tif``
(0.10 m, town) when present, else a procedural texture. Its warped copy: rotation 20 deg, scale 0.85,
perspective 1.5e-4, gain 1.15, bias +12. Each extractor runs once untimed (warm-up) and then is timed on the
tile; matching quality is the RANSAC (MAGSAC, 3 px) homography fitted to the matches, compared with the true
one at the tile centre. "fp16" rows repeat the match with descriptors rounded to float16 (the cache format).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from wildnav.features import Features, get_extractor  # noqa: E402
from wildnav.features.cache import load_cache_file, save_features  # noqa: E402
from wildnav.features.synthetic import (  # noqa: E402
    check_homography,
    textured_image,
    warp_homography,
    warped_copy,
)
from wildnav.features.weights import find_weights  # noqa: E402

REAL = ROOT.parent / "shared" / "data" / "rasters" / "5b90f92da0d7280005fab355_4310.tif"
W, H = 1400, 1200


def tile_image() -> tuple[np.ndarray, str]:
    if REAL.is_file():
        import rasterio
        from rasterio.windows import Window

        with rasterio.open(REAL) as ds:
            rgb = ds.read([1, 2, 3], window=Window(300, 400, W, H))
        return np.ascontiguousarray(np.transpose(rgb, (1, 2, 0))), f"real orthophoto crop ({REAL.name})"
    return textured_image(W, H, seed=5), "procedural texture (real orthophoto absent)"


def fp16(f: Features) -> Features:
    return Features(f.keypoints, f.scores, f.descriptors.astype(np.float16).astype(np.float32), f.image_size)


def top(f: Features, n: int) -> Features:
    """The ``n`` strongest keypoints (features are sorted by score)."""
    return Features(f.keypoints[:n], f.scores[:n], f.descriptors[:n], f.image_size)


CPU_TIMES: list[float] = []  # process CPU seconds of the last timed() call (load-independent)


def timed(fn, repeat: int = 1):
    """(result, median wall seconds); the median CPU seconds go to CPU_TIMES[-1]."""
    times, cpu, out = [], [], None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    CPU_TIMES.append(statistics.median(cpu))
    return out, statistics.median(times)


def run(names: list[str], threads: int, repeat: int) -> tuple[list[dict], str]:
    image, what = tile_image()
    true_h = warp_homography(W, H, angle_deg=20.0, scale=0.85, perspective=1.5e-4, shift=(20.0, -15.0))
    warped = warped_copy(image, true_h, gain=1.15, bias=12.0)
    rows = []
    for spec in names:
        name, _, side = spec.partition("@")
        overrides: dict = {"descriptor_dtype": "float32"}
        if side:
            overrides["max_side"] = int(side)
        if name == "superpoint" and find_weights("superpoint") is None:
            rows.append({"extractor": spec, "note": "skipped: superpoint_v1.pth absent (non-commercial weights)"})
            continue
        ext = get_extractor(name, threads=threads, overrides=overrides)
        ext.extract(image[:480, :640])  # warm-up
        f0, t_ext = timed(lambda ext=ext: ext.extract(image), repeat)
        cpu_ext = CPU_TIMES[-1]
        f1 = ext.extract(warped)
        matcher = ext.matcher()
        matcher.match(f0, f1)  # warm-up
        m32, t_match = timed(lambda matcher=matcher, f0=f0, f1=f1: matcher.match(f0, f1), repeat)
        cpu_match = CPU_TIMES[-1]
        c32 = check_homography(f0, f1, m32, true_h)
        k0, k1 = top(f0, 1024), top(f1, 1024)
        m1k, t_match1k = timed(lambda matcher=matcher, k0=k0, k1=k1: matcher.match(k0, k1), repeat)
        cpu_match1k = CPU_TIMES[-1]
        c1k = check_homography(k0, k1, m1k, true_h)
        h0, h1 = fp16(f0), fp16(f1)
        m16 = matcher.match(h0, h1)
        c16 = check_homography(h0, h1, m16, true_h)
        with tempfile.TemporaryDirectory() as tmp:
            path = save_features(Path(tmp) / "t.npz", h0, {"bench": True}, "float16")
            size = path.stat().st_size
            _, t_load = timed(lambda path=path: load_cache_file(path), 20)
        rows.append({
            "extractor": spec, "model_side": int(ext.conf["max_side"]), "s_per_tile": t_ext, "keypoints": len(f0),
            "cpu_ext": cpu_ext, "cpu_match": cpu_match, "cpu_match1k": cpu_match1k,
            "cache_kb": size / 1024, "load_ms": t_load * 1e3, "match_s": t_match, "matcher": type(matcher).__name__,
            "matches": c32.matches, "inliers": c32.inliers, "err_px": c32.centre_error_px,
            "match1k_s": t_match1k, "inliers1k": c1k.inliers, "err1k_px": c1k.centre_error_px,
            "matches16": c16.matches, "inliers16": c16.inliers, "err16_px": c16.centre_error_px,
        })
        print(f"  {spec}: {t_ext:.2f} s, {len(f0)} kp, {c32.inliers} inliers", file=sys.stderr, flush=True)
    return rows, what


def table(rows: list[dict], what: str, threads: int, load: str) -> str:
    head = ("| extractor | model input (max side) | s / tile (wall; CPU) | keypoints | cache KB / tile | "
            "cache load ms | matcher | match s / pair (wall; CPU) | matches | inliers | centre err px | "
            "fp16: matches / inliers / err px | top-1024 kp: match s (wall; CPU) / inliers / err px |")
    lines = [
        f"Tile: 1400x1200 {what}; warped copy: rot 20 deg, scale 0.85, perspective 1.5e-4, brightness x1.15 +12. "
        f"CPU threads: {threads}; load average at start: {load} on 2 cores (above ~2 the wall times are "
        "upper bounds); CPU = process CPU seconds (all threads), a load-independent measure: on an idle machine "
        "the wall time lies between CPU/threads and CPU.",
        "",
        head,
        "|" + "---|" * (head.count("|") - 1),
    ]
    for r in rows:
        if "note" in r:
            lines.append(f"| {r['extractor']} | {r['note']} |" + " |" * (head.count("|") - 3))
            continue
        lines.append(
            f"| {r['extractor']} | {r['model_side']} | {r['s_per_tile']:.2f}; {r['cpu_ext']:.2f} | {r['keypoints']} | "
            f"{r['cache_kb']:.0f} | {r['load_ms']:.1f} | {r['matcher']} | {r['match_s']:.2f}; {r['cpu_match']:.2f} | "
            f"{r['matches']} | "
            f"{r['inliers']} | {r['err_px']:.2f} | {r['matches16']} / {r['inliers16']} / {r['err16_px']:.2f} | "
            f"{r['match1k_s']:.2f}; {r['cpu_match1k']:.2f} / {r['inliers1k']} / {r['err1k_px']:.2f} |"
        )
    return "\n".join(lines)


NOTE = (
    "Reading the table: `aliked` and `disk` (model input 800 px) match the warped tile as well as at 1024 px "
    "(same inliers within a few %, centre error < 1 px both) for ~35-40 % less CPU, which "
    "is why the registry uses 800. float16 descriptors (the cache format) give exactly the same matches, inliers "
    "and centre error as float32 in every row, at half the cache size. LightGlue costs several CPU seconds per "
    "2048x2048 pair on this CPU and roughly half with each side's 1024 strongest keypoints, still with hundreds "
    "of inliers and sub-pixel centre error: a localizer matching a photo against several tiles should cap the "
    "keypoints it feeds LightGlue (features are sorted by score, so `keypoints[:n]` is the top n)."
)


def record(text: str) -> None:
    """Replace the "features" section of bench/RESULTS.md (created when missing)."""
    try:
        from bench.results_md import record_section
    except ModuleNotFoundError:  # run as a script: bench/ itself is on sys.path
        from results_md import record_section

    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    record_section("features", f"`.venv/bin/python bench/bench_features.py` ({when})\n\n{text}\n\n{NOTE}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1, help="timed runs per extractor (median)")
    ap.add_argument("--extractors", default="aliked,aliked@1024,disk,disk@1024,sift,superpoint",
                    help="comma list; NAME@SIDE overrides max_side")
    ap.add_argument("--no-record", action="store_true", help="do not update bench/RESULTS.md")
    args = ap.parse_args(argv)
    load = " ".join(f"{v:.1f}" for v in os.getloadavg())
    rows, what = run(args.extractors.split(","), args.threads, args.repeat)
    text = table(rows, what, args.threads, load)
    print(text)
    if not args.no_record:
        record(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
