"""Benchmark: ``tilegen build`` throughput (output tiles/s) and peak RSS.

    .venv/bin/python bench/bench_tilegen.py                 # 20000x20000 px raster + 2x2 km XYZ at 0.15 m
    .venv/bin/python bench/bench_tilegen.py --size 8000     # a smaller raster (quicker)
    .venv/bin/python bench/bench_tilegen.py --xyz-km 1      # a smaller XYZ area

Cases (each in its own Python process, so each peak RSS is its own):

* ``raster``: a synthetic RGB GeoTIFF of SIZE x SIZE px at 0.1 m in UTM 35N (generated once under
  ``bench/out/tilegen/``, git-ignored), tiled into 1400x1200 px tiles with 25 % overlap (same CRS and GSD:
  the warp is a copy, so this measures the read/encode/write path);
* ``raster-warp``: the same raster reprojected to EPSG:3067 at 0.15 m (every pixel resampled);
* ``xyz-cold``: a loopback XYZ server (JPEG tiles, 127.0.0.1, default politeness: 2 connections) covering
  KM x KM km at 0.15 m (zoom 19 at 60 N), empty cache;
* ``xyz-warm``: the same build again into a new folder, every source tile from the disk cache;
* ``plan-5km``: planning a 5x5 km map at 0.15 m (tasks and source-tile count), no fetching;
* ``features-pool`` (``--features-pool``): the README's pre-flight step as a user runs it, ``tilegen build -s R
  -o M --features aliked`` (default ``--workers``: the CPU count) on a 7700x4800 px synthetic world (``wildnav.world``,
  0.1 m: 48 tiles), against
  the same command with ``--workers 1``; each a CLI subprocess with a timeout (issue 11: the pool used to hang).

Peak RSS is the builder process's own high-water mark (``VmHWM``; worker processes, if any, via
``ru_maxrss`` of its children). CPU s is the
builder process's user+system time (the loopback server runs in the parent and is not counted): a fairer
number than wall time on a shared machine.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out" / "tilegen"
GSD_RASTER = 0.1
ORIGIN = (500_000.0, 6_700_000.0)  # UTM 35N, about 60.4 N 27.0 E


def make_raster(size: int, height: int | None = None) -> Path:
    """The big synthetic GeoTIFF, ``size`` x ``height`` (default square) px (written once, strip by strip)."""
    import numpy as np
    import rasterio
    from rasterio.transform import from_origin
    from rasterio.windows import Window

    width, height = size, height or size
    path = OUT / (f"raster_{size}.tif" if width == height else f"raster_{width}x{height}.tif")
    if path.is_file():
        return path
    OUT.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".part.tif")
    profile = {
        "driver": "GTiff", "width": width, "height": height, "count": 3, "dtype": "uint8", "crs": "EPSG:32635",
        "transform": from_origin(*ORIGIN, GSD_RASTER, GSD_RASTER), "tiled": True, "blockxsize": 512,
        "blockysize": 512, "compress": "deflate", "predictor": 2, "photometric": "RGB", "BIGTIFF": "IF_SAFER",
    }  # fmt: skip
    rng = np.random.default_rng(7)
    strip = 512
    xx = np.arange(width, dtype=np.float32)[None, :]
    with rasterio.open(tmp, "w", **profile) as dst:
        for r0 in range(0, height, strip):
            h = min(strip, height - r0)
            yy = np.arange(r0, r0 + h, dtype=np.float32)[:, None]
            base = 110 + 50 * np.sin(xx / 97.0) * np.cos(yy / 131.0) + 30 * np.sin((xx + yy) / 23.0)
            noise = rng.integers(0, 24, (3, h, width), dtype=np.uint8)
            img = np.clip(base[None] + noise, 1, 255).astype(np.uint8)
            img[1] = np.clip(img[1].astype(np.int16) + 15, 0, 255).astype(np.uint8)
            dst.write(img, window=Window(0, r0, width, h))
    tmp.replace(path)
    return path


# --------------------------------------------------------------------------------------------- XYZ server
def _jpeg_bodies(n: int = 16) -> list[bytes]:
    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(1)
    out = []
    for i in range(n):
        yy, xx = np.mgrid[0:256, 0:256]
        base = 120 + 60 * np.sin((xx + 13 * i) / 17.0) * np.cos(yy / 11.0)
        img = np.clip(base[..., None] + rng.integers(0, 40, (256, 256, 3)), 0, 255).astype(np.uint8)
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=85)
        out.append(buf.getvalue())
    return out


class _Server:
    def __init__(self) -> None:
        bodies = _jpeg_bodies()
        self.count = 0
        self.bytes = 0
        lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *a: object) -> None:
                pass

            def do_GET(self) -> None:
                z, x, y = (int(p.split(".")[0]) for p in self.path.strip("/").split("/")[-3:])
                body = bodies[(x * 31 + y * 17 + z) % len(bodies)]
                with lock:
                    outer.count += 1
                    outer.bytes += len(body)
                self.send_response(200)
                self.send_header("Content-Type", "image/jpeg")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/{{z}}/{{x}}/{{y}}.jpg"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def stop(self) -> None:
        self.httpd.shutdown()


# --------------------------------------------------------------------------------------------- one case
_CHILD = r"""
import json, resource, sys, time
from pathlib import Path
from tilegen.build import build_map, plan_build
from wildnav.geo import LngLatBbox
spec = json.loads(sys.argv[1])
kw = spec["kw"]
if "bbox" in kw:
    kw["bbox"] = LngLatBbox(*kw["bbox"])
if "tile_size" in kw:
    kw["tile_size"] = tuple(kw["tile_size"])
t0 = time.perf_counter()
if spec.get("plan_only"):
    plan = plan_build(spec["sources"], Path(spec["out"]), **kw)
    res = {"tiles": len(plan.tasks), "source_tiles": plan.source_tiles, "written": 0}
else:
    rep = build_map(spec["sources"], Path(spec["out"]), **kw)
    res = {"tiles": rep.planned, "written": rep.tiles_written, "complete": rep.complete,
           "fetched": rep.fetched, "from_cache": rep.from_cache}
res["seconds"] = time.perf_counter() - t0
ru, ruc = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
res["cpu_s"] = ru.ru_utime + ru.ru_stime + ruc.ru_utime + ruc.ru_stime
try:  # VmHWM: this process's own peak (ru_maxrss survives exec and would include the forking parent's)
    hwm = next(ln for ln in open("/proc/self/status") if ln.startswith("VmHWM:"))
    res["rss_mb"] = int(hwm.split()[1]) / 1024
except (OSError, StopIteration):
    res["rss_mb"] = ru.ru_maxrss / 1024
res["children_rss_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
print("RESULT " + json.dumps(res))
"""


def run_case(sources: list[str], out: Path, plan_only: bool = False, **kw: object) -> dict[str, object]:
    spec = {"sources": sources, "out": str(out), "kw": kw, "plan_only": plan_only}
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(spec, default=str)], capture_output=True,
                          text=True, env=env, cwd=ROOT)  # fmt: skip
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"case failed ({proc.returncode}): {proc.stderr[-2000:]}")


def features_pool(timeout_s: float = 1800.0) -> list[tuple[str, str, dict[str, object]]]:
    """``tilegen build --features aliked`` with the default workers vs ``--workers 1`` (CLI subprocesses)."""
    import shutil

    from wildnav.mapformat import MapFolder, sha256_file

    raster = OUT / "world_7700x4800.tif"  # real texture (the sine raster above has no ALIKED keypoints)
    if not raster.is_file():
        from wildnav.world import generate_world

        OUT.mkdir(parents=True, exist_ok=True)
        generate_world(raster, size_px=(7700, 4800), gsd_m=0.1, seed=3, overviews=False)
    rows = []
    maps = {}
    tilegen = [sys.executable, "-m", "tilegen", "-q", "build", "-s", str(raster), "--features", "aliked"]
    for label, extra in (("features-pool", []), ("features-serial", ["--workers", "1"])):
        out = OUT / label
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        before = os.times()
        proc = subprocess.run([*tilegen, "-o", str(out), *extra], capture_output=True, text=True, timeout=timeout_s,
                              cwd=ROOT)  # fmt: skip
        after = os.times()
        if proc.returncode != 0:
            raise RuntimeError(f"{label} failed ({proc.returncode}): {proc.stderr[-2000:]}")
        manifest = MapFolder(out).load()
        maps[label] = {t.id: sha256_file(out / t.file) for t in manifest.tiles}
        workers = "default (" + str(os.cpu_count()) + ")" if not extra else "1"
        rows.append((label, f"7700x4800 px world, 0.1 m, --features aliked, --workers {workers}", {
            "tiles": len(manifest.tiles), "written": len(manifest.tiles), "seconds": time.perf_counter() - t0,
            "cpu_s": (after.children_user + after.children_system) - (before.children_user + before.children_system),
            "rss_mb": 0.0, "children_rss_mb": 0.0, "complete": manifest.complete,
        }))  # fmt: skip
        print(rows[-1], flush=True)
    same = maps["features-pool"] == maps["features-serial"]
    speedup = float(rows[1][2]["seconds"]) / float(rows[0][2]["seconds"])  # type: ignore[arg-type]
    print(f"features pool: same tiles as --workers 1: {same}; speed-up {speedup:.2f}x", flush=True)
    return rows


def _bbox_km(km: float, lon: float = 24.94, lat: float = 60.17) -> list[float]:
    import math

    dlat = km * 1000 / 111_320.0
    dlon = km * 1000 / (111_320.0 * math.cos(math.radians(lat)))
    return [lon, lat, lon + dlon, lat + dlat]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=20000, help="raster side in pixels (default 20000)")
    ap.add_argument("--xyz-km", type=float, default=2.0, help="XYZ area side in km (default 2)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--skip-warp", action="store_true", help="skip the reprojection case")
    ap.add_argument("--features-pool", action="store_true", help="run only the features-pool case (CLI, 35 tiles)")
    args = ap.parse_args()
    if args.features_pool:
        _print_table(features_pool(), "default")
        return 0

    rows: list[tuple[str, str, dict[str, object]]] = []
    t0 = time.perf_counter()
    raster = make_raster(args.size)
    gen_s = time.perf_counter() - t0
    print(f"raster {raster.name}: {raster.stat().st_size / 1e6:.0f} MB on disk (generated in {gen_s:.0f} s)",
          flush=True)  # fmt: skip
    work = Path(tempfile.mkdtemp(prefix="bench-tilegen-", dir=OUT))
    try:
        res = run_case([str(raster)], work / "raster", workers=args.workers)
        rows.append(("raster", f"{args.size}x{args.size} px, 0.1 m, same CRS", res))
        print(rows[-1], flush=True)
        if not args.skip_warp:
            res = run_case([str(raster)], work / "raster-warp", crs="EPSG:3067", gsd=0.15, workers=args.workers)
            rows.append(("raster-warp", f"{args.size}x{args.size} px -> EPSG:3067 0.15 m", res))
            print(rows[-1], flush=True)
        srv = _Server()
        try:
            bbox = _bbox_km(args.xyz_km)
            common = {"bbox": bbox, "gsd": 0.15, "cache_dir": str(work / "cache"), "workers": args.workers,
                      "yes": True}  # fmt: skip
            res = run_case([srv.url], work / "xyz-cold", **common)
            res["requests"] = srv.count
            res["download_mb"] = round(srv.bytes / 1e6, 1)
            rows.append(("xyz-cold", f"{args.xyz_km:g}x{args.xyz_km:g} km, 0.15 m, loopback, 2 conns", res))
            print(rows[-1], flush=True)
            before = srv.count
            res = run_case([srv.url], work / "xyz-warm", **common)
            res["requests"] = srv.count - before
            rows.append(("xyz-warm", f"{args.xyz_km:g}x{args.xyz_km:g} km, 0.15 m, from cache", res))
            print(rows[-1], flush=True)
        finally:
            srv.stop()
        res = run_case(["http://127.0.0.1:9/{z}/{x}/{y}.jpg"], work / "plan", plan_only=True, bbox=_bbox_km(5.0),
                       gsd=0.15)  # fmt: skip
        rows.append(("plan-5km", "5x5 km, 0.15 m: plan only", res))
    finally:
        import shutil

        shutil.rmtree(work, ignore_errors=True)

    _print_table(rows, args.workers)
    return 0


def _print_table(rows: list[tuple[str, str, dict[str, object]]], workers: object) -> None:
    print()
    print(f"tilegen build benchmark ({os.cpu_count()} CPUs, workers={workers}, 1400x1200 px tiles, overlap 0.25)")
    print("| case | what | output tiles | source tiles fetched | seconds | tiles/s | CPU s | tiles/CPU-s | peak RSS MB |")  # noqa: E501
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, what, r in rows:
        secs = float(r["seconds"])  # type: ignore[arg-type]
        written = int(r.get("written", 0))  # type: ignore[arg-type]
        tps = f"{written / secs:.2f}" if written else "-"
        fetched = r.get("requests", r.get("source_tiles", "-"))
        rss = max(float(r["rss_mb"]), float(r["children_rss_mb"]))  # type: ignore[arg-type]
        cpu = float(r.get("cpu_s", 0.0))  # type: ignore[arg-type]
        tpc = f"{written / cpu:.2f}" if written and cpu else "-"
        rss_txt = f"{rss:.0f}" if rss else "-"
        print(f"| {name} | {what} | {r['tiles']} | {fetched} | {secs:.1f} | {tps} | {cpu:.1f} | {tpc} | {rss_txt} |")
    random.seed(0)


if __name__ == "__main__":
    sys.exit(main())
