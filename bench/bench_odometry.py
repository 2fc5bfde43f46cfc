"""Visual odometry (wildnav.odometry) against the truth, by height, over the demo world and the real areas.

    .venv/bin/python bench/bench_odometry.py                    # demo/world.tif and ../shared/data/real/areas/*.tif
    .venv/bin/python bench/bench_odometry.py --raster R.tif ... # any rasters

For each raster and height: ``--pairs`` frame pairs 0.2 s apart at random places (within 300 m of the raster's
centre), a random speed (0-2 m/s at or below 20 m, 0.5-8 m/s above), course and attitude (roll and pitch
N(0, 3 deg), any heading; between the frames N(0, 1 deg) more roll and pitch and N(0, 3 deg) of yaw), rendered
at 320x240 (H20T optics) by wildnav.simulate's renderer, the attitudes given exactly. It prints how many pairs
gave a velocity, the error's median and maximum, how many errors were within 2 sigma (per axis: 2 sqrt(2)
sigma radially), and how many were off by more than 1 m/s ("wrong").
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.common import load_note, record  # noqa: E402
from wildnav.camera import camera_preset  # noqa: E402
from wildnav.geo import GEOD  # noqa: E402
from wildnav.odometry import OdometryConfig, OdometryFrame, camera_pose, ground_velocity  # noqa: E402
from wildnav.simulate import GeoSource, ViewPose, render_view  # noqa: E402

HEIGHTS = (2.0, 3.0, 5.0, 10.0, 20.0, 40.0, 80.0, 120.0)
REAL = ROOT.parent / "shared" / "data" / "real" / "areas"


def run(raster: Path, heights: tuple[float, ...], pairs: int, seed: int,
        config: OdometryConfig | None = None) -> list[dict[str, float]]:
    cam = camera_preset("h20t", 320)
    rng = np.random.default_rng(seed)
    rows = []
    with GeoSource(raster) as src:
        lon0, lat0 = src.center_lonlat
        for h in heights:
            errs, sig, times = [], [], []
            for _ in range(pairs):
                lon, lat = GEOD.fwd(lon0, lat0, rng.uniform(0, 360), rng.uniform(0, 300))[:2]
                speed = rng.uniform(0.5, 8.0) if h > 20 else rng.uniform(0.0, 2.0)
                course, dt = rng.uniform(0, 360), 0.2
                att0 = (rng.normal(0, 3), rng.normal(0, 3), rng.uniform(0, 360))
                att1 = (att0[0] + rng.normal(0, 1), att0[1] + rng.normal(0, 1), att0[2] + rng.normal(0, 3))
                lon1, lat1 = GEOD.fwd(lon, lat, course, speed * dt)[:2]
                frames = []
                for lo, la, att, t in ((lon, lat, att0, 0.0), (lon1, lat1, att1, dt)):
                    p = camera_pose(h, att)
                    view = render_view(src, cam, ViewPose(lo, la, h, p.heading_deg, p.pitch_deg, p.roll_deg))
                    frames.append(OdometryFrame(t, cv2.cvtColor(view.image, cv2.COLOR_RGB2GRAY), cam, p))
                t0 = time.perf_counter()
                vel = ground_velocity(*frames, config)
                times.append(time.perf_counter() - t0)
                if vel is None:
                    continue
                vn, ve = speed * math.cos(math.radians(course)), speed * math.sin(math.radians(course))
                errs.append(math.hypot(vel.vn - vn, vel.ve - ve))
                sig.append(vel.sigma_mps)
            e, s = np.array(errs), np.array(sig)
            rows.append({
                "raster": raster.stem, "height_m": h, "pairs": pairs, "velocities": len(e),
                "median_mps": float(np.median(e)) if len(e) else math.nan,
                "max_mps": float(e.max()) if len(e) else math.nan,
                "within_2sigma": float(np.mean(e <= 2 * math.sqrt(2) * s)) if len(e) else math.nan,
                "wrong": int(np.sum(e > 1.0)), "ms": 1000 * float(np.median(times)),
            })  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--raster", action="append", help="a GeoTIFF (repeatable; default: the demo's and the real areas)")
    ap.add_argument("--pairs", type=int, default=20, help="frame pairs per raster and height")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--min-contrast", type=float, default=OdometryConfig.min_contrast,
                    help="OdometryConfig.min_contrast (grey levels; 0: every corner)")
    ap.add_argument("--no-record", action="store_true", help="print the table only")
    args = ap.parse_args(argv)
    rasters = [Path(r) for r in args.raster] if args.raster else [
        p for p in [ROOT / "demo" / "world.tif", *sorted(REAL.glob("*.tif"))] if p.is_file()]  # fmt: skip
    if not rasters:
        print("no rasters: make demo first, or give --raster", file=sys.stderr)
        return 1
    note, t0 = load_note(), time.time()
    lines = ["| raster | height | velocities | median error | max error | within 2 sigma | wrong (> 1 m/s) | ms/pair |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    print("\n".join(lines))
    for raster in rasters:
        for r in run(raster, HEIGHTS, args.pairs, args.seed, OdometryConfig(min_contrast=args.min_contrast)):
            lines.append(f"| {r['raster']} | {r['height_m']:g} m | {r['velocities']}/{r['pairs']} | "
                         f"{r['median_mps']:.3f} m/s | {r['max_mps']:.3f} m/s | {100 * r['within_2sigma']:.0f} % | "
                         f"{r['wrong']} | {r['ms']:.1f} |")  # fmt: skip
            print(lines[-1], flush=True)
    if not args.no_record:
        when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(t0))
        record("odometry", f"`.venv/bin/python bench/bench_odometry.py {' '.join(argv or sys.argv[1:])}` ({when}, "
                           f"{note}; min_contrast {args.min_contrast:g}; see the module docstring for the views):"
                           "\n\n" + "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
