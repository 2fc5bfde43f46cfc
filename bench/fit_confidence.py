"""Fit the localizer's confidence model on a development set of simulated views (``python bench/fit_confidence.py``).

Builds a synthetic world, a map of its western ~65 %, renders views with known poses all over the world
(inside the map and outside it; rotated, rescaled, tilted, photometrically changed, some with a wrong
heading), localizes each, and fits :func:`wildnav.confidence.fit_logistic` on "the best guess is within 50 m".
The intercept is then lowered until, on the views that pass the geometric checks, confidence >= 0.5 is
wrong by > 50 m in under 1 %. Prints the coefficients for ``wildnav/confidence.py`` and the calibration
result (also on a held-out half). Rows are saved to ``bench/out/confidence/devset.jsonl``.

Options: ``--views N`` (default 160), ``--extractor NAME`` (default aliked), ``--reuse`` (refit saved rows).
``WILDNAV_LOCALIZER_CONF='{"pose_from_homography": false}'`` (JSON) passes localizer options, for A/B runs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "localize"))
OUT = ROOT / "bench" / "out" / "confidence"


TILE = (320, 256)
PHOTO = (480, 360)


def build(extractor: str, out: Path) -> tuple[Path, Path]:
    from localize_synth import Raster

    from tilegen.build import build_map
    from wildnav.geo import LngLatBbox, to_lonlat
    from wildnav.world import generate_world

    world = out / "world.tif"
    if not world.exists():
        generate_world(world, size_px=(1800, 1200), gsd_m=0.5, seed=21, overviews=False)
    r = Raster.open(world)
    h, w = r.rgb.shape[:2]
    t = r.transform
    xs = np.array([t.c + 4 * t.a, t.c + t.a * w * 0.65])
    ys = np.array([t.f + t.e * (h - 4), t.f + 4 * t.e])
    lon, lat = to_lonlat(r.crs, np.array([xs[0], xs[1], xs[0], xs[1]]), np.array([ys[0], ys[0], ys[1], ys[1]]))
    bbox = LngLatBbox(
        float(np.max(lon[[0, 2]])), float(np.max(lat[[0, 1]])), float(np.min(lon[[1, 3]])), float(np.min(lat[[2, 3]]))
    )
    m = out / f"map_{extractor}_{TILE[0]}x{TILE[1]}"
    if not (m / "map.json").exists():
        build_map([str(world)], m, bbox=bbox, gsd=0.5, tile_size=TILE, features=extractor, crs=r.crs)
    return world, m


def collect(extractor: str, n_views: int, seed: int = 5) -> list[dict]:
    from localize_synth import Raster, render_view, truth_lonlat

    from wildnav.accuracy import result_sigma_m
    from wildnav.camera import CameraModel, CameraPose
    from wildnav.features import configure_threads
    from wildnav.geo import distance_m
    from wildnav.localize import single_localizer
    from wildnav.metadata import PhotoMetadata

    configure_threads(2)
    OUT.mkdir(parents=True, exist_ok=True)
    world, map_dir = build(extractor, OUT)
    raster = Raster.open(world)
    loc = single_localizer(map_dir, extractor, **json.loads(os.environ.get("WILDNAV_LOCALIZER_CONF", "{}")))
    cam = CameraModel.from_diagonal_fov(PHOTO[0], PHOTO[1], 80.0)
    f35 = cam.fx / np.hypot(*PHOTO) * np.hypot(36, 24)
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n_views):
        inside = rng.random() < 0.7
        fx = rng.uniform(0.06, 0.6) if inside else rng.uniform(0.78, 0.95)
        fy = rng.uniform(0.1, 0.9)
        e, n = raster.xy(fx, fy)
        heading = rng.uniform(0, 360)
        pose = CameraPose(e, n, rng.uniform(50, 120), heading, -90 + rng.uniform(-10, 10), rng.uniform(-6, 6))
        photo = {
            "brightness": rng.uniform(0.7, 1.3),
            "contrast": rng.uniform(0.6, 1.2),
            "gamma": rng.uniform(0.7, 1.4),
            "blur": rng.choice([0.0, 0.0, 1.0, 2.5]),
            "noise": rng.choice([0.0, 0.01, 0.04]),
            "seed": i,
        }
        img = render_view(raster, cam, pose, **photo)
        heading_err = rng.normal(0, 4) if rng.random() < 0.85 else rng.uniform(25, 70) * rng.choice([-1, 1])
        alt_err = rng.uniform(0.9, 1.1) if rng.random() < 0.85 else rng.uniform(0.5, 1.8)
        meta = PhotoMetadata(
            f"v{i:04d}.jpg",
            PHOTO[0],
            PHOTO[1],
            focal_35mm=f35,
            relative_altitude_m=pose.altitude_m * alt_err,
            gimbal_yaw_deg=heading + heading_err,
            gimbal_pitch_deg=pose.pitch_deg,
            gimbal_roll_deg=pose.roll_deg,
        )
        t0 = time.perf_counter()
        r = loc.localize(img, meta)
        dt = time.perf_counter() - t0
        lon, lat = truth_lonlat(raster, pose)
        err = distance_m(r.guess_longitude, r.guess_latitude, lon, lat) if r.guess_latitude is not None else None
        row = {
            "seed": seed,
            "view": i,
            "inside": bool(inside),
            "status": r.status,
            "inliers": r.inliers,
            "matches": r.matches,
            "inlier_ratio": r.inlier_ratio,
            "second_ratio": r.second_ratio,
            "scale_error": r.scale_error if np.isfinite(r.scale_error) else None,
            "rank_score": r.rank_score,
            "guess_error_m": err,
            "heading_error_deg": float(heading_err),
            "altitude_error": float(alt_err),
            "time_s": dt,
            "sigma_m": result_sigma_m(r, loc.manifest.gsd_m, inflation=1.0),  # per-fix 1-sigma, uninflated
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    with open(OUT / f"devset_{extractor}_{seed}.jsonl", "w") as fh:
        fh.writelines(json.dumps(r) + "\n" for r in rows)
    return rows


def fit(rows: list[dict], matcher_type: str) -> None:
    from wildnav.confidence import FEATURE_NAMES, confidence_features, conservative_intercept, fit_logistic, model_for

    COEFFICIENTS, INTERCEPT = model_for(matcher_type)

    usable = [r for r in rows if r["guess_error_m"] is not None and r["inliers"] > 0]
    checks_ok = np.array([r["status"] in ("fix", "no_fix:low_confidence") for r in usable])
    x = np.array(
        [
            confidence_features(r["inliers"], r["inlier_ratio"], r["second_ratio"], r["scale_error"] or float("nan"))
            for r in usable
        ]
    )
    wrong = np.array([r["guess_error_m"] > 50.0 for r in usable])

    def report(name: str, w: np.ndarray, b: float, sel: np.ndarray) -> str:
        z = x[sel] @ w + b
        conf = z >= 0
        n = int(conf.sum())
        bad = int((conf & wrong[sel]).sum())
        return f"{name}: {n} confident fixes of {int(sel.sum())} views passing the checks, {bad} wrong by > 50 m"

    print(
        f"{len(rows)} views, {len(usable)} with a hypothesis, {int(checks_ok.sum())} pass the geometric checks, "
        f"{int(wrong.sum())} best guesses wrong by > 50 m ({int((wrong & checks_ok).sum())} of them pass the checks)"
    )
    print(report("current coefficients", np.array(COEFFICIENTS), INTERCEPT, checks_ok))
    w, b = fit_logistic(x, ~wrong, l2=1.0)
    b2 = conservative_intercept(x[checks_ok], wrong[checks_ok], w, b)
    print(report("fitted", w, b2, checks_ok))
    half = np.arange(len(usable)) % 2 == 0
    wh, bh = fit_logistic(x[half], ~wrong[half], l2=1.0)
    bh2 = conservative_intercept(x[half & checks_ok], wrong[half & checks_ok], wh, bh)
    print(report("held-out half (fit on the other half)", wh, bh2, ~half & checks_ok))
    print(f'MODELS["{matcher_type}"] = ({tuple(round(float(v), 3) for v in w)}, {round(float(b2), 3)})', FEATURE_NAMES)
    print(f"(intercept before the conservative shift: {b:.3f})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--views", type=int, default=160)
    ap.add_argument("--extractor", default="aliked")
    ap.add_argument("--seed", type=int, default=5, help="view seed (run several seeds in parallel, then --reuse)")
    ap.add_argument("--reuse", action="store_true", help="refit the rows saved by earlier runs (all seeds)")
    ap.add_argument("--build-only", action="store_true")
    args = ap.parse_args()
    if args.build_only:
        OUT.mkdir(parents=True, exist_ok=True)
        build(args.extractor, OUT)
        return 0
    if args.reuse:
        rows = []
        for saved in sorted(OUT.glob(f"devset_{args.extractor}_*.jsonl")):
            rows += [json.loads(line) for line in saved.read_text().splitlines() if line.strip()]
    else:
        rows = collect(args.extractor, args.views, args.seed)
    from wildnav.features import resolve_conf

    fit(rows, resolve_conf(args.extractor)["matcher"]["type"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
