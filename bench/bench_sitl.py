"""GNSS-free flight in the loop: ArduPilot SITL flies an AUTO mission on wildnav's fixes alone (issue 20).

    .venv/bin/python bench/bench_sitl.py --sitl PATH --instance N       # the demo world (makes demo/ first)
    .venv/bin/python bench/bench_sitl.py --map MAP --raster RASTER ...   # any map and the imagery to render

The loop (:mod:`wildnav.sitl`): SITL instance N at the map's location; ``wildnav run --camera sim:RASTER
--mavlink tcp:...SERIAL1 --mavlink-gps-id 1`` renders each frame at SITL's true pose (SIMSTATE), localizes it
and feeds GPS_INPUT as GPS2 at 5 Hz (wildnav.gpsbridge); the bench is the ground station on SERIAL0; SERIAL2
stays free for an outside observer. Take-off on SITL's simulated GPS (GPS1) to the flight height, wildnav's
fixes on GPS2 for a while, then GPS1 off (``SIM_GPS1_ENABLE`` 0) and an AUTO mission (a lawn-mower over the
map and a transit back) flown and landed on wildnav alone.

``--faults water,link,restart,wrong`` adds a detour over water, a 5 s link drop, a restart of wildnav and one
wrong fix 200 m off. For the last 30 m of the landing, where the photos stop giving fixes, EKF3 takes its velocity
from wildnav's visual odometry (``VISION_SPEED_ESTIMATE``, source set 2; ``--landing vo``, the default);
``--landing wildnav`` keeps the fixes alone to the ground, ``--landing flow`` SITL's own optical-flow sensor;
``--cruise-velocity vo`` gives EKF3 the odometry's velocity in the whole flight;
``--observer`` records SERIAL2 as an outside observer would.

Written to ``--out`` (default bench/out/sitl/NAME): ``errors.csv`` (truth, EKF, its error, EKF_STATUS_REPORT
flags and test ratios, GPS1/GPS2 fix types over time), ``fixes.csv`` (wildnav's results), ``loop.png`` (truth,
EKF and fixes over the map; the errors over time), ``summary.json`` (the numbers of bench/RESULTS.md "sitl", the
faults, the status texts). Exit 0 only when the mission was flown to the end and the vehicle landed.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import itertools
import json
import logging
import math
import socket
import subprocess
import sys
import tempfile
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from wildnav.camera import camera_preset  # noqa: E402
from wildnav.flight import REPEATS  # noqa: E402
from wildnav.geo import WGS84, distance_m, transformer  # noqa: E402
from wildnav.mapformat import MANIFEST_NAME  # noqa: E402
from wildnav.simulate import GeoSource, flyable_rect, footprint_radius_m  # noqa: E402
from wildnav.sitl import (  # noqa: E402
    FLOW_LANDING_PARAMS,
    GNSS_LOSS_PARAMS,
    VO_LANDING_PARAMS,
    LoopTimes,
    Sitl,
    SitlError,
    Vehicle,
    ekf_errors,
    find_sitl,
    gnss_off,
    interpolate,
    start_wildnav,
    stop_process,
    wait_gps2_fix,
    wait_gps_ready,
    wildnav_command,
)

log = logging.getLogger("bench.sitl")
DEMO = ROOT / "demo"
DEMO_MAP = DEMO / "maps" / "synthetic-finland"
DEMO_WORLD = DEMO / "world.tif"
CAMERA = "h20t"
TILT_MARGIN_DEG = 10.0  # the camera's footprint, tilted this much, stays over the map


def ensure_demo() -> None:
    if (DEMO_MAP / MANIFEST_NAME).is_file() and DEMO_WORLD.is_file():
        return
    log.info("demo/ is absent: wildnav demo --out demo")
    subprocess.run([sys.executable, "-c", "from wildnav.cli import main; main()", "demo", "--out", str(DEMO),
                    "--no-plots"], check=True, cwd=ROOT)  # fmt: skip


def plan_mission(raster: Path, altitude_m: float, legs: int,
                 water_m: float = 0.0) -> tuple[list[tuple[float, float]], Any, Any]:  # fmt: skip
    """A lawn-mower of ``legs`` legs along the long side of the flyable rectangle, then a transit back to the
    start: ``(lat, lon)`` waypoints, the local frame and the rectangle. ``water_m`` > 0: first a detour from the
    start out over the water, ``water_m`` past the shore, and back."""
    cam = camera_preset(CAMERA, width=1024)
    with GeoSource(raster) as src:
        frame, (x0, y0, x1, y1) = flyable_rect(src, footprint_radius_m(cam, altitude_m, TILT_MARGIN_DEG))
        start = (x0, y0)
        water_pt = water_detour(src, frame, start, water_m) if water_m > 0 else None
        if water_m > 0 and water_pt is None:
            raise SitlError(f"{raster}: no water found for the water fault")
    if x1 <= x0 or y1 <= y0:
        raise SitlError(f"{raster}: too small for a flight at {altitude_m:g} m")
    pts: list[tuple[float, float]] = []
    along_x = (x1 - x0) >= (y1 - y0)
    for i in range(legs):
        f = i / max(legs - 1, 1)
        if along_x:
            y = y0 + f * (y1 - y0)
            a, b = ((x0, y), (x1, y)) if i % 2 == 0 else ((x1, y), (x0, y))
        else:
            x = x0 + f * (x1 - x0)
            a, b = ((x, y0), (x, y1)) if i % 2 == 0 else ((x, y1), (x, y0))
        pts += [a, b]
    if water_pt is not None:  # a detour out over the water (featureless) from the first leg's start, and back
        pts[1:1] = [water_pt, pts[0]]
    pts.append(pts[0])  # the transit back, across the pattern
    lon, lat = transformer(frame, WGS84).transform([p[0] for p in pts], [p[1] for p in pts])
    return list(zip(lat, lon, strict=True)), frame, (x0, y0, x1, y1)


def path_length_m(wps: list[tuple[float, float]]) -> float:
    return sum(distance_m(a[1], a[0], b[1], b[0]) for a, b in itertools.pairwise(wps))


def read_fixes(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def fix_errors(fixes: list[dict[str, str]], truth: list[tuple[float, float, float]]) -> list[dict[str, float]]:
    """Each fix's error against the truth at its capture time, with its sigma."""
    out = []
    for r in fixes:
        if r.get("status") != "fix" or not r.get("capture_time"):
            continue
        t = datetime.fromisoformat(r["capture_time"].replace("Z", "+00:00")).timestamp()
        tr = interpolate(truth, t)
        if tr is None:
            continue
        err = distance_m(float(r["longitude"]), float(r["latitude"]), tr[1], tr[0])
        sigma = float(r["sigma_m"]) if r.get("sigma_m") else math.nan
        out.append({"t": t, "error_m": err, "sigma_m": sigma, "lat": float(r["latitude"]),
                    "lon": float(r["longitude"])})  # fmt: skip
    return out


def vo_errors(rows: list[dict[str, str]], truth: list[tuple[float, float, float]]) -> list[dict[str, float]]:
    """Each visual-odometry velocity against the truth's (SIMSTATE positions differenced over the same span)."""
    out = []
    for r in rows:
        t, dt = float(r["t_unix"]), max(float(r["dt_s"]), 0.1)
        a, b = interpolate(truth, t - dt / 2), interpolate(truth, t + dt / 2)
        if a is None or b is None:
            continue
        d = distance_m(a[1], a[0], b[1], b[0])
        az = math.atan2(math.radians(b[1] - a[1]) * math.cos(math.radians(a[0])), math.radians(b[0] - a[0]))
        tn, te = d / dt * math.cos(az), d / dt * math.sin(az)
        vn, ve, sigma = float(r["vn_mps"]), float(r["ve_mps"]), float(r["sigma_mps"])
        out.append({"t": t, "vn": vn, "ve": ve, "true_vn": round(tn, 3), "true_ve": round(te, 3),
                    "error_mps": round(math.hypot(vn - tn, ve - te), 3), "sigma_mps": sigma,
                    "height_m": float(r["height_m"]), "tracks": int(r["tracks"])})  # fmt: skip
    return out


def vo_report(vo: list[dict[str, float]], times: LoopTimes) -> dict[str, Any]:
    """The visual odometry's error, over the whole flight and below FLOW_BELOW_M in the landing."""
    def part(rows: list[dict[str, float]]) -> dict[str, float]:
        errs = [r["error_mps"] for r in rows]
        cover = [r for r in rows if r["error_mps"] <= 2 * math.sqrt(2) * r["sigma_mps"]]  # 2 sigma per axis
        return {**{k: round(v, 3) for k, v in stats(errs).items()},
                "median": round(sorted(errs)[len(errs) // 2], 3) if errs else math.nan,
                "within_2sigma": round(len(cover) / len(rows), 3) if rows else math.nan}  # fmt: skip

    low = [r for r in vo if times.mission_end and r["t"] > times.mission_end and r["height_m"] < FLOW_BELOW_M]
    return {"all": part(vo), "landing_below_flow_m": part(low)}


def landing_report(gcs: Vehicle, times: LoopTimes) -> dict[str, float]:
    """The EKF's error in the landing: the worst from the last waypoint to the disarm, and at touchdown (the
    last sample before the disarm)."""
    if times.mission_end is None or times.landed is None:
        return {}
    errs = ekf_errors(gcs.record, times.mission_end, times.landed)
    if not errs:
        return {}
    return {"max_m": round(max(e for _, e in errs), 2), "touchdown_m": round(errs[-1][1], 2)}


def stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0, "rmse": math.nan, "mean": math.nan, "max": math.nan}
    return {"n": len(values), "rmse": math.sqrt(sum(v * v for v in values) / len(values)),
            "mean": sum(values) / len(values), "max": max(values)}  # fmt: skip


def failsafes(gcs: Vehicle, times: LoopTimes) -> list[str]:
    """Status texts that say failsafe or EKF trouble up to the disarm, and a LAND/RTL the mission did not ask
    for (``summary["after_disarm"]`` has the texts that came later)."""
    bad = [f"{t - times.start:.0f} s: {text}" for t, text in gcs.record.texts
           if any(w in text.lower() for w in ("failsafe", "ekf variance", "glitch", "lane switch"))
           and (times.landed is None or t <= times.landed)]
    end = times.mission_end or math.inf
    for t, mode in gcs.record.modes:
        if mode in (6, 9) and times.mission_start and times.mission_start < t < end:
            bad.append(f"{t - times.start:.0f} s: mode {mode} (RTL/LAND) before the mission's end")
    return bad


def _latest(samples: list[tuple[Any, ...]], t: float, start: int) -> tuple[tuple[Any, ...] | None, int]:
    """The last of time-ordered ``samples`` at or before ``t``, searching from index ``start``; and its index."""
    i = start
    while i + 1 < len(samples) and samples[i + 1][0] <= t:
        i += 1
    return (samples[i] if samples and samples[i][0] <= t else None), i


def write_errors_csv(path: Path, gcs: Vehicle, times: LoopTimes) -> None:
    """One row per EKF position: the truth, the error, and the newest EKF_STATUS_REPORT (flags, the position and
    velocity test ratios) and GPS1/GPS2 fix types at that time."""
    r = gcs.record
    with path.open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["t_s", "phase", "truth_latitude", "truth_longitude", "ekf_latitude", "ekf_longitude",
                    "relative_alt_m", "error_m", "ekf_flags", "pos_horiz_variance", "velocity_variance",
                    "gps1_fix", "gps2_fix"])  # fmt: skip
        fi = g1 = g2 = 0
        for t, lat, lon, alt in r.ekf:
            tr = interpolate(r.truth, t)
            if tr is None or lat == 0.0:
                continue
            phase = ("gnss_on" if times.gnss_off is None or t < times.gnss_off else
                     "mission" if times.mission_end is None or t <= times.mission_end else "landing")  # fmt: skip
            flags, fi = _latest(r.ekf_flags, t, fi)
            gps1, g1 = _latest(r.gps1, t, g1)
            gps2, g2 = _latest(r.gps2, t, g2)
            w.writerow([f"{t - times.start:.2f}", phase, f"{tr[0]:.8f}", f"{tr[1]:.8f}", f"{lat:.8f}", f"{lon:.8f}",
                        f"{alt:.1f}", f"{distance_m(lon, lat, tr[1], tr[0]):.3f}",
                        f"0x{flags[1]:x}" if flags else "", f"{flags[2]:.3f}" if flags else "",
                        f"{flags[3]:.3f}" if flags else "", gps1[1] if gps1 else "",
                        gps2[1] if gps2 else ""])  # fmt: skip


def plot_loop(path: Path, raster: Path, gcs: Vehicle, fixes: list[dict[str, float]], times: LoopTimes,
              title: str, events: list[dict[str, Any]] = ()) -> None:  # fmt: skip
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    r = gcs.record
    with GeoSource(raster) as src:
        left, bottom, right, top = src.bounds
        step = max((right - left) / 900.0, src.res)
        xs, ys = np.meshgrid(np.arange(left, right, step), np.arange(top, bottom, -step))
        img, _, t = src.read(xs.ravel(), ys.ravel(), step / src.res)
        to_map = transformer(WGS84, src.crs)
        extent = (t.c, t.c + t.a * img.shape[1], t.f + t.e * img.shape[0], t.f)

        def xy(lat: list[float], lon: list[float]) -> tuple[Any, Any]:
            return to_map.transform(lon, lat)

        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(15, 6), gridspec_kw={"width_ratios": [1.4, 1]})
        ax.imshow(img, extent=extent)
        tt = [p for p in r.truth if p[1] != 0.0]
        ax.plot(*xy([p[1] for p in tt], [p[2] for p in tt]), "-", color="white", lw=2.5, label="truth (SIMSTATE)")
        ek = [p for p in r.ekf if p[1] != 0.0]
        ax.plot(*xy([p[1] for p in ek], [p[2] for p in ek]), "-", color="tab:red", lw=1.2, label="EKF")
        if fixes:
            ax.plot(*xy([f["lat"] for f in fixes], [f["lon"] for f in fixes]), ".", color="yellow", ms=4,
                    label="wildnav fixes")  # fmt: skip
        ax.set_xlim(left, right)
        ax.set_ylim(bottom, top)
        ax.set_title(title)
        ax.legend(loc="lower right", fontsize=8)
        ax.ticklabel_format(useOffset=False, style="plain")
        epsg = src.crs.to_epsg()
        ax.set_xlabel(f"easting (m, {f'EPSG:{epsg}' if epsg else src.crs.name})")
        ax.set_ylabel("northing (m)")
    errs = ekf_errors(r, times.start, math.inf)
    ax2.plot([e[0] - times.start for e in errs], [e[1] for e in errs], color="tab:red", lw=1, label="EKF error")
    if fixes:
        ax2.plot([f["t"] - times.start for f in fixes], [f["error_m"] for f in fixes], ".", ms=3, color="tab:olive",
                 label="fix error")  # fmt: skip
    marks = [(times.gnss_off, "GNSS off", "k"), (times.mission_end, "mission end", "k")]
    marks += [(e["t"], e["fault"], "tab:blue") for e in events]
    for mark, name, color in marks:
        if mark:
            ax2.axvline(mark - times.start, color=color, ls="--", lw=0.8)
            ax2.text(mark - times.start, 0.97, f" {name}", fontsize=8, color=color, va="top",
                     transform=ax2.get_xaxis_transform())  # fmt: skip
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("horizontal error (m)")
    ax2.set_ylim(0, max(8.0, min(30.0, max((e[1] for e in errs), default=8.0) * 1.1)))
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


class LinkProxy:
    """A TCP relay between wildnav and SITL's SERIAL1 that can drop everything for a while (a link loss)."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(("127.0.0.1", 0))
        self.server.listen(4)
        self.port = self.server.getsockname()[1]
        self.drop_until = 0.0
        self._stop = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._stop:
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            try:
                up = socket.create_connection(("127.0.0.1", self.target_port))
            except OSError:
                client.close()
                continue
            for a, b in ((client, up), (up, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    def _pipe(self, src: Any, dst: Any) -> None:
        try:
            while not self._stop:
                data = src.recv(65536)
                if not data:
                    break
                if time.time() >= self.drop_until:
                    dst.sendall(data)
        except OSError:
            pass
        finally:
            for sock in (src, dst):
                with contextlib.suppress(OSError):
                    sock.close()

    def drop(self, seconds: float) -> None:
        self.drop_until = time.time() + seconds

    def close(self) -> None:
        self._stop = True
        self.server.close()


FAULTS = ("water", "link", "restart", "wrong")
FAULT_AT_S = {"link": 60.0, "restart": 110.0, "wrong": 160.0}  # seconds after the mission's start
# the water fault: seconds of nadir over water, out and back. The camera still sees the shore for part of it:
# 20 s over water gave an 11 s gap between fixes at 120 m and 8 m/s (bench/RESULTS.md "sitl"); 30 s aims at 20 s
WATER_S = 30.0
LANDINGS = ("wildnav", "flow", "vo")
FLOW_BELOW_M = 30.0  # --landing flow: the height at which EKF3 takes its velocity from the optical flow


def water_detour(src: GeoSource, frame: Any, start: tuple[float, float], over_m: float) -> tuple[float, float] | None:
    """Where a detour from ``start`` (in ``frame``) out over the water should turn back so that the nadir is over
    water for ``over_m`` metres each way: on the line to the darkest, most uniform ninth of the raster (the demo
    world's water), ``over_m`` past the shore. None when the raster has no such water."""
    import numpy as np

    left, bottom, right, top = src.bounds
    step = max((right - left) / 300.0, src.res)
    xs, ys = np.meshgrid(np.arange(left, right, step), np.arange(top, bottom, -step))
    img, valid, tr = src.read(xs.ravel(), ys.ravel(), step / src.res)
    gray = img.astype(np.float32).mean(axis=2)
    h, w = gray.shape

    def score(x: float, y: float, half: int) -> float:  # low: dark and uniform; no data is never water
        col, row = ~tr * (x, y)
        r, c = int(row), int(col)
        win = (slice(max(0, r - half), r + half + 1), slice(max(0, c - half), c + half + 1))
        if gray[win].size == 0 or valid[win].mean() < 0.9:
            return math.inf
        return float(gray[win].mean() + 3 * gray[win].std())

    cells = [(score(*(tr * (fx * w, fy * h)), max(h, w) // 8), fx, fy)
             for fy in (0.15, 0.5, 0.85) for fx in (0.15, 0.5, 0.85)]  # fmt: skip
    best = min(cells)
    if best[0] > 110:
        return None
    cx, cy = tr * (best[1] * w, best[2] * h)
    sx, sy = transformer(frame, src.crs).transform(*start)
    dist = math.hypot(cx - sx, cy - sy)
    half = max(1, round(20.0 / step))  # 40 m windows along the line
    for d in np.arange(0.0, dist, 2.0):
        x, y = sx + (cx - sx) * d / dist, sy + (cy - sy) * d / dist
        if score(x, y, half) < 110:  # the shore
            d = min(d + over_m, dist)
            ex, ey = transformer(src.crs, frame).transform(sx + (cx - sx) * d / dist, sy + (cy - sy) * d / dist)
            return float(ex), float(ey)
    return None


def inject_wrong_fix(gcs: Vehicle, offset_m: float) -> None:
    """One GPS_INPUT for GPS2 (gps_id 1), ``offset_m`` east of the EKF's position, as a confident 3-D fix."""
    from wildnav.geo import GEOD
    from wildnav.localize import LocalizationResult
    from wildnav.mavlink import gps_input_fields

    _, lat, lon, _ = gcs.record.ekf[-1]
    lon2, lat2, _ = GEOD.fwd(lon, lat, 90.0, offset_m)
    res = LocalizationResult("wrong", "fix", latitude=lat2, longitude=lon2)
    res.extra["sigma_m"] = 1.0
    fields = gps_input_fields(res, time.time(), gps_id=1, alt_msl_m=None)
    gcs.conn.mav.gps_input_send(**fields)


def fault_report(gcs: Vehicle, events: list[dict[str, Any]], fixes: list[dict[str, float]],
                 times: LoopTimes) -> list[dict[str, Any]]:  # fmt: skip
    """Per fault: the EKF's worst error in the 30 s after it, and the longest gap between fixes around it."""
    out = []
    for e in events:
        t = e["t"]
        # the water's turn-back point: the gap began about half the time over water (and the footprint) before it
        lead = WATER_S / 2 + 5.0 if e["fault"] == "water" else 0.0
        errs = [v for _, v in ekf_errors(gcs.record, t - lead, t + 30.0)]
        ts = sorted(f["t"] for f in fixes if t - lead - 10.0 <= f["t"] <= t + 40.0)
        gap = max((b - a for a, b in itertools.pairwise(ts)), default=math.nan)
        before = [v for _, v in ekf_errors(gcs.record, t - lead - 10.0, t - lead)]
        out.append({"fault": e["fault"], "at_s": round(t - times.start, 1),
                    "ekf_before_m": round(max(before), 2) if before else math.nan,
                    "ekf_max_30s_m": round(max(errs), 2) if errs else math.nan,
                    "ekf_at_30s_m": round(errs[-1], 2) if errs else math.nan,
                    "longest_fix_gap_s": round(gap, 1),
                    "fixes_30s_after": sum(1 for f in fixes if t < f["t"] <= t + 30.0)})  # fmt: skip
    return out


def monitor(gcs: Vehicle, times: LoopTimes, every_s: float = 10.0) -> bool:
    """Log the state every ``every_s`` seconds; raise when the vehicle leaves AUTO before the mission's end."""
    now = time.time()
    r = gcs.record
    if gcs.mode in (6, 9) and times.mission_end is None:
        raise SitlError(f"the vehicle switched to {'RTL' if gcs.mode == 6 else 'LAND'} during the mission")
    if now - getattr(gcs, "_logged", 0.0) >= every_s:
        gcs._logged = now  # type: ignore[attr-defined]
        err = ekf_errors(r, now - 2.0, now)
        log.info("t %.0f s: mode %s, EKF flags 0x%x, GPS1 fix %s, GPS2 fix %s, EKF error %.1f m", now - times.start,
                 gcs.mode, r.ekf_flags[-1][1] if r.ekf_flags else 0, r.gps1[-1][1] if r.gps1 else None,
                 r.gps2[-1][1] if r.gps2 else None, err[-1][1] if err else math.nan)  # fmt: skip
    return True


def _raise(text: str) -> bool:
    raise SitlError(text)


def run_loop(args: argparse.Namespace) -> dict[str, Any]:
    sitl_bin = Path(args.sitl) if args.sitl else find_sitl()
    if sitl_bin is None or not sitl_bin.is_file():
        raise SitlError("no ArduPilot SITL binary: give --sitl PATH or set WILDNAV_SITL")
    if args.map is None:
        ensure_demo()
    map_dir = Path(args.map) if args.map else DEMO_MAP
    raster = Path(args.raster) if args.raster else (DEMO_WORLD if args.map is None else map_dir)
    name = args.name or map_dir.name
    out = Path(args.out) if args.out else ROOT / "bench" / "out" / "sitl" / name
    out.mkdir(parents=True, exist_ok=True)
    faults = [f for f in args.faults.split(",") if f]
    if [f for f in faults if f not in FAULTS]:
        raise SitlError(f"--faults: choose from {', '.join(FAULTS)}, got {args.faults}")
    # the water fault: the nadir over water for WATER_S in all (half out, half back)
    water_m = args.speed * WATER_S / 2 if "water" in faults else 0.0
    wps, _, _ = plan_mission(raster, args.altitude, args.legs, water_m=water_m)
    length = path_length_m(wps)
    log.info("mission: %d waypoints, %.0f m at %g m/s, %g m above the ground", len(wps), length, args.speed,
             args.altitude)  # fmt: skip
    if (args.landing == "vo" or args.cruise_velocity == "vo") and not args.vo_rate:
        raise SitlError("--landing vo and --cruise-velocity vo need wildnav's visual odometry (--vo-rate > 0)")
    if args.landing == "flow" and args.cruise_velocity == "vo":
        raise SitlError("--cruise-velocity vo needs --landing vo (--landing flow sets up no visual odometry)")
    params = {**GNSS_LOSS_PARAMS, "WPNAV_SPEED": args.speed * 100.0}
    if args.landing == "flow":
        params.update(FLOW_LANDING_PARAMS)
    elif args.landing == "vo" or args.cruise_velocity == "vo":
        params.update(VO_LANDING_PARAMS)
    if args.cruise_velocity == "vo":  # EKF3 source set 1 (the whole flight): velocity from wildnav's odometry too
        params["EK3_SRC1_VELXY"] = 6
    for kv in args.param:
        k, _, v = kv.partition("=")
        params[k] = float(v)
    times = LoopTimes(start=time.time())
    summary: dict[str, Any] = {"start_unix": round(times.start, 3),
                               "map": str(map_dir), "raster": str(raster), "altitude_m": args.altitude,
                               "speed_mps": args.speed, "frame_rate_hz": args.rate, "speedup": args.speedup,
                               "instance": args.instance, "mission_m": round(length), "velocity": args.velocity,
                               "repeats": args.repeats, "landing": args.landing,
                               "cruise_velocity": args.cruise_velocity, "vo_rate_hz": args.vo_rate,
                               "mount": args.mount}
    with tempfile.TemporaryDirectory(prefix="wildnav-sitl-") as tmp:
        sitl = Sitl(sitl_bin, home=(wps[0][0], wps[0][1], args.home_alt), workdir=tmp, instance=args.instance,
                    params=params, speedup=args.speedup)  # fmt: skip
        procs: dict[str, Any] = {"wildnav": None, "csvs": [], "vo_csvs": []}
        events: list[dict[str, Any]] = []
        # SERIAL2 (tcp 5763+10N) stays free for an outside observer; --observer takes it to check that one sees
        # the same errors as the bench's own link
        with sitl, Vehicle(sitl.url(0)) as gcs, (Vehicle(sitl.url(2), sysid=254) if args.observer
                                                  else contextlib.nullcontext()) as observer:  # fmt: skip
            proxy = LinkProxy(sitl.port(1)) if "link" in faults else None
            url = f"tcp:127.0.0.1:{proxy.port}" if proxy else sitl.url(1)

            def launch() -> None:
                csv_path = Path(tmp) / f"fixes-{len(procs['csvs'])}.csv"
                procs["csvs"].append(csv_path)
                vo_csv = Path(tmp) / f"vo-{len(procs['csvs'])}.csv"
                procs["vo_csvs"].append(vo_csv)
                cmd = wildnav_command(map_dir, raster, url, csv_path, rate_hz=args.rate,
                                      extra=["--mavlink-velocity", args.velocity, "--mavlink-repeats", args.repeats,
                                             "--vo-rate", f"{args.vo_rate:g}", "--vo-csv", str(vo_csv),
                                             "--photometric", args.photometric,
                                             "--mount", args.mount, "--extractor", args.extractor])  # fmt: skip
                procs["wildnav"] = start_wildnav(cmd, out / "wildnav.log")

            def inject() -> None:
                """The faults due at this time of the mission (see FAULT_AT_S)."""
                if times.mission_start is None:
                    return
                t = time.time() - times.mission_start
                done = {e["fault"] for e in events}
                if "water" in faults and "water" not in done and any(seq == 2 for _, seq in gcs.record.reached):
                    events.append({"fault": "water", "t": time.time()})  # at the turn-back point over the water
                    log.info("fault: water (turning back, %.0f s into the mission)", t)
                for fault, at in FAULT_AT_S.items():
                    if fault in faults and fault not in done and t >= at:
                        events.append({"fault": fault, "t": time.time()})
                        log.info("fault: %s (%.0f s into the mission)", fault, t)
                        if fault == "link" and proxy is not None:
                            proxy.drop(5.0)
                        elif fault == "restart":
                            procs["wildnav"].kill()
                            procs["wildnav"].wait()
                            launch()
                        elif fault == "wrong":
                            inject_wrong_fix(gcs, 200.0)

            def handover() -> None:
                """--landing flow / vo: EKF3 source set 2 (optical-flow / visual-odometry velocity) once the landing
                is below FLOW_BELOW_M."""
                if args.landing in ("flow", "vo") and times.mission_end is not None and "flow_on" not in summary \
                        and gcs.relative_alt < FLOW_BELOW_M:  # fmt: skip
                    gcs.set_ekf_source_set(2)
                    summary["flow_on"] = round(time.time() - times.start, 1)
                    log.info("EKF3 source set 2 (%s velocity) at %.0f m", args.landing, gcs.relative_alt)

            def alive() -> bool:
                monitor(gcs, times)
                inject()
                handover()
                proc = procs["wildnav"]
                return proc.poll() is None or _raise(f"wildnav run exited {proc.returncode}: see {out / 'wildnav.log'}")

            try:
                launch()
                gcs.alive = alive
                wait_gps_ready(gcs, timeout_s=120.0)
                log.info("GPS1 ready, EKF using it (%.0f s)", time.time() - times.start)
                gcs.set_mode("GUIDED")
                gcs.arm()
                gcs.takeoff(args.altitude)
                times.airborne = time.time()
                log.info("at %g m (%.0f s)", args.altitude, times.airborne - times.start)
                wait_gps2_fix(gcs, 5.0, timeout_s=60.0)
                gnss_off(gcs)
                times.gnss_off = time.time()
                log.info("GNSS off (%.0f s)", times.gnss_off - times.start)
                last = gcs.upload_mission([(lat, lon, args.altitude) for lat, lon in wps])
                gcs.start_mission()
                times.mission_start = time.time()
                expected = length / args.speed
                gcs.wait(lambda: any(seq >= last - 1 for _, seq in gcs.record.reached), expected * 2.5 + 120,
                         "the mission's last waypoint")  # fmt: skip
                times.mission_end = time.time()
                log.info("mission flown (%.0f s after GNSS off)", times.mission_end - times.gnss_off)
                gcs.wait(lambda: not gcs.armed, 240.0, "landing and disarming")
                times.landed = time.time()
            except (SitlError, KeyboardInterrupt) as exc:
                summary["error"] = str(exc) or type(exc).__name__
                log.error("%s", summary["error"])
            finally:
                stop_process(procs["wildnav"])
                if proxy is not None:
                    proxy.close()
            rows = [r for c in procs["csvs"] for r in read_fixes(c)]
            fixes_csv = out / "fixes.csv"
            if rows:
                with fixes_csv.open("w", newline="") as fh:
                    w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n", extrasaction="ignore")
                    w.writeheader()
                    w.writerows(rows)
            fixes = fix_errors(rows, gcs.record.truth)
            vo = vo_errors([r for c in procs["vo_csvs"] for r in read_fixes(c)], gcs.record.truth)
            if vo:
                with (out / "vo.csv").open("w", newline="") as fh:
                    w = csv.DictWriter(fh, fieldnames=list(vo[0]), lineterminator="\n")
                    w.writeheader()
                    w.writerows(vo)
            summary["faults"] = fault_report(gcs, events, fixes, times)
            write_errors_csv(out / "errors.csv", gcs, times)
            off, end = times.gnss_off or math.inf, times.mission_end or times.landed or time.time()
            mission = [e for _, e in ekf_errors(gcs.record, off, end)]
            fix_in = [f for f in fixes if off <= f["t"] <= end]
            covered = [f for f in fix_in if math.isfinite(f["sigma_m"]) and f["error_m"] <= 2 * f["sigma_m"]]
            summary.update({
                "flown_to_end": times.mission_end is not None and times.landed is not None,
                "gnss_off_s": round(end - off, 1) if times.gnss_off else 0.0,
                "ekf_error_gnss_off": {k: round(v, 2) for k, v in stats(mission).items()},
                "observer_ekf_error_gnss_off": {k: round(v, 2) for k, v in
                                                stats([e for _, e in ekf_errors(observer.record, off, end)]).items()}
                                               if observer is not None else {},
                "fixes_gnss_off": len(fix_in),
                "fix_rate_hz": round(len(fix_in) / (end - off), 2) if times.gnss_off and end > off else 0.0,
                "fix_error": {k: round(v, 2) for k, v in stats([f["error_m"] for f in fix_in]).items()},
                "fix_2sigma_coverage": round(len(covered) / len(fix_in), 3) if fix_in else math.nan,
                "vo": vo_report(vo, times),
                "landing_ekf_error": landing_report(gcs, times),
                "failsafes": failsafes(gcs, times),
                "after_disarm": [f"{t - times.start:.0f} s: {x}" for t, x in gcs.record.texts
                                 if times.landed is not None and t > times.landed],
                "texts": [f"{t - times.start:.0f} s: {x}" for t, x in gcs.record.texts][-60:],
                "timeline_s": {k: round(v - times.start, 1) for k, v in vars(times).items() if v and k != "start"},
            })  # fmt: skip
            try:
                plot_loop(out / "loop.png", raster, gcs, fix_in, times,
                          f"{name}: {args.altitude:g} m, {args.speed:g} m/s, frames {args.rate:g} Hz", events)
            except Exception as exc:  # a plot must not lose the numbers
                log.warning("plot failed: %s", exc)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sitl", help="the arducopter SITL binary (default: $WILDNAV_SITL, ../shared, PATH)")
    ap.add_argument("--instance", type=int, default=0, help="SITL instance (-I N: ports 5760+10N...)")
    ap.add_argument("--map", help="map folder (default: the demo's, made first when absent)")
    ap.add_argument("--raster", help="imagery the camera photographs (default: the demo's world, or the map)")
    ap.add_argument("--name", help="name of the run (default: the map's)")
    ap.add_argument("--altitude", type=float, default=120.0, help="flight height above the ground (m)")
    ap.add_argument("--speed", type=float, default=8.0, help="mission ground speed (m/s)")
    ap.add_argument("--legs", type=int, default=3, help="lawn-mower legs")
    ap.add_argument("--extractor", default="aliked", help="the map's feature configuration")
    ap.add_argument("--rate", type=float, default=2.0, help="camera frames per second (at most: one at a time)")
    ap.add_argument("--speedup", type=float, default=1.0, help="SITL speed-up (1: real time)")
    ap.add_argument("--velocity", default="autopilot", help="how wildnav propagates a fix: autopilot, track, none")
    ap.add_argument("--repeats", default="weighted", choices=REPEATS, help="how the bridge weighs one fix's messages")
    ap.add_argument("--photometric", default="mild", help="none, mild or strong")
    ap.add_argument("--mount", default="gimbal", help="the camera: gimbal (nadir) or fixed (tilts with the airframe)")
    ap.add_argument("--home-alt", type=float, default=25.0, help="ground altitude AMSL at home (m)")
    ap.add_argument("--faults", default="", help="comma list of " + ", ".join(FAULTS) + " (default: none)")
    ap.add_argument("--landing", default="vo", choices=LANDINGS, help="wildnav (fixes only, to the ground), "
                    f"vo: below {FLOW_BELOW_M:g} m EKF3 takes wildnav's visual odometry as its velocity (EKF source "
                    "set 2), or flow: SITL's own optical-flow sensor instead")
    ap.add_argument("--vo-rate", type=float, default=5.0, help="wildnav's visual odometry rate (Hz; 0: off)")
    ap.add_argument("--cruise-velocity", default="none", choices=("none", "vo"), help="EKF3's velocity source in "
                    "flight (source set 1): none (IMU and positions) or vo (wildnav's visual odometry)")
    ap.add_argument("--observer", action="store_true", help="record SITL's SERIAL2 as an outside observer would "
                    "(default: SERIAL2 is left free)")
    ap.add_argument("--param", action="append", default=[], help="NAME=VALUE: a SITL parameter (repeatable)")
    ap.add_argument("--out", help="output folder (default bench/out/sitl/NAME)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("wildnav.sitl").setLevel(logging.WARNING)
    s = run_loop(args)
    e = s.get("ekf_error_gnss_off", {})
    o = s.get("observer_ekf_error_gnss_off", {})
    print("| map | flown | GNSS off | mission | EKF RMSE | EKF max | SERIAL2 observer RMSE / max | fixes | fix RMSE "
          "| 2-sigma | failsafes |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    print(f"| {Path(s['map']).name} | {s.get('flown_to_end')} | {s.get('gnss_off_s')} s | {s['mission_m']} m | "
          f"{e.get('rmse')} m | {e.get('max')} m | {o.get('rmse')} / {o.get('max')} m | "
          f"{s.get('fixes_gnss_off')} ({s.get('fix_rate_hz')} Hz) | "
          f"{s.get('fix_error', {}).get('rmse')} m | {s.get('fix_2sigma_coverage')} | {len(s.get('failsafes', []))} |")
    return 0 if s.get("flown_to_end") else 1


if __name__ == "__main__":
    sys.exit(main())
