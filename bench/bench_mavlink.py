"""MAVLink output and live camera input (issue 13): GPS_INPUT latency, and no backlog from a live source.

Run: ``.venv/bin/python bench/bench_mavlink.py [--seconds 300] [--rate 2] [--threads 2]``. It prints a table and
writes it into bench/RESULTS.md, section "mavlink". The world, map, photos and video are cached in
bench/out/mavlink/.

Set-up: a synthetic world (seed 13, 2800x2400 px at 0.25 m/px) built by ``tilegen.build.build_map`` into
1400x1200 tiles with real ALIKED caches (the default configuration); 40 views rendered by
``wildnav simulate`` (H20T field of view, 640x480, 100 m, heading 0, no tilt) along a north-south line. The
autopilot is the pymavlink peer of tests/mavlink/mavkit.py in its own process on loopback UDP: it streams
HEARTBEAT / ATTITUDE (yaw 0) / GLOBAL_POSITION_INT (100 m above home) and logs every GPS_INPUT with its arrival
time.

1. Photos: ``wildnav run --photos`` (the 40 JPEGs, DJI XMP) ``--mavlink``: every fix must arrive once, in photo
   order, with the CSV's lat/lon to 1e-7 deg; latency = the GPS_INPUT's arrival at the peer minus the start of
   the photo's processing, against the photo's localization time (goal: <= localization time + 50 ms).
2. Live: a video of the views (each held 2 s, along the line and back, 5 fps, as long as ``--seconds``),
   read by ``--camera`` in real time at ``--rate`` with ATTITUDE and altitude from the peer: frame age at
   localization (goal: <= one period + the localization time, always), its trend over the run, memory, and the
   same latency.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out" / "mavlink"
VIDEO_FPS = 5.0
HOLD_S = 2.0
VIEWS = 40
WIDTH = 640
ALTITUDE_M = 100.0

PEER = r"""
import json, os, sys, time
sys.path.insert(0, sys.argv[3])
from mavkit import AutopilotPeer
parent = os.getppid()
peer = AutopilotPeer(port=int(sys.argv[1]), yaw_deg=0.0, relative_alt_m=float(sys.argv[4])).start()
seen = 0
with open(sys.argv[2], "w") as fh:
    while os.getppid() == parent and not os.path.exists(sys.argv[2] + ".stop"):
        got = peer.messages("GPS_INPUT")
        for r in got[seen:]:
            m = r.msg
            fh.write(json.dumps({"recv": r.t, "time_usec": m.time_usec, "lat": m.lat, "lon": m.lon,
                                 "fix_type": m.fix_type}) + "\n")
        seen = len(got)
        fh.flush()
        time.sleep(0.05)
peer.stop()
"""


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, max(0, round(q / 100.0 * (len(s) - 1))))]


def build() -> tuple[Path, list[Path], list[dict[str, str]]]:
    """World, ALIKED map and the simulated views (cached)."""
    import rasterio

    from tilegen.build import build_map
    from wildnav.geo import WGS84, transformer
    from wildnav.simulate import TRUTH_NAME, Waypoint, simulate_flight
    from wildnav.world import generate_world

    OUT.mkdir(parents=True, exist_ok=True)
    world = OUT / "world.tif"
    if not world.is_file():
        generate_world(world, size_px=(2800, 2400), gsd_m=0.25, seed=13)
    map_dir = OUT / "map"
    report = build_map([str(world)], map_dir, features="aliked", workers=1, progress=True, resume=True)
    assert report.complete, report
    shots = OUT / "views"
    if not (shots / TRUTH_NAME).is_file():
        with rasterio.open(world) as ds:
            b, crs = ds.bounds, ds.crs
        tr = transformer(crs, WGS84)
        x = (b.left + b.right) / 2.0
        wps = []
        for i in range(VIEWS):
            y = b.bottom + 120.0 + (b.top - b.bottom - 240.0) * i / (VIEWS - 1)
            lon, lat = tr.transform(x, y)
            wps.append(Waypoint(float(lon), float(lat), 0.0))
        simulate_flight(world, shots, waypoints=wps, altitude_m=ALTITUDE_M, width=WIDTH, tilt_noise_deg=0.0,
                        heading_noise_deg=0.0, seed=3)  # fmt: skip
    truth = list(csv.DictReader((shots / TRUTH_NAME).open()))
    return map_dir, [shots / r["filename"] for r in truth], truth


def view_of(frame_index: int, views: int = VIEWS) -> int:
    """The view shown in a video frame: each held HOLD_S, there and back again (a continuous flight)."""
    k = (frame_index // round(HOLD_S * VIDEO_FPS)) % (2 * views - 2)
    return k if k < views else 2 * views - 2 - k


def make_video(photos: list[Path], seconds: float) -> Path:
    """The views along the line and back, each held HOLD_S, for ``seconds`` (MJPG, cached)."""
    import cv2

    path = OUT / f"flight_pingpong_{round(seconds)}s.avi"
    if path.is_file():
        return path
    frames = [cv2.imread(str(p)) for p in photos]
    h, w = frames[0].shape[:2]
    tmp = path.with_suffix(".part.avi")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"MJPG"), VIDEO_FPS, (w, h))
    for i in range(round(seconds * VIDEO_FPS)):
        writer.write(frames[view_of(i, len(frames))])
    writer.release()
    tmp.replace(path)
    return path


class Peer:
    """The pymavlink autopilot in a child process (exits with its parent); its GPS_INPUT log as JSON lines."""

    def __init__(self, log: Path) -> None:
        sys.path.insert(0, str(ROOT / "tests" / "mavlink"))
        from mavkit import free_udp_port

        self.port, self.log = free_udp_port(), log
        log.unlink(missing_ok=True)
        Path(str(log) + ".stop").unlink(missing_ok=True)
        self.proc = subprocess.Popen([sys.executable, "-c", PEER, str(self.port), str(log),
                                      str(ROOT / "tests" / "mavlink"), str(ALTITUDE_M)])  # fmt: skip
        time.sleep(1.0)

    @property
    def url(self) -> str:
        return f"udpout:127.0.0.1:{self.port}"

    def close(self) -> list[dict[str, Any]]:
        time.sleep(0.5)
        Path(str(self.log) + ".stop").touch()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        Path(str(self.log) + ".stop").unlink(missing_ok=True)
        return [json.loads(line) for line in self.log.read_text().splitlines() if line.strip()]


def invoke(args: list[str]) -> Any:
    from typer.testing import CliRunner

    from wildnav.cli import app

    res = CliRunner().invoke(app, args)
    if res.exit_code != 0:
        raise SystemExit(f"wildnav {' '.join(args)} failed:\n{res.output}")
    return res


def unix(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def photos_part(map_dir: Path, photos: list[Path], threads: int) -> dict[str, Any]:
    out = OUT / "photos.csv"
    peer = Peer(OUT / "peer_photos.jsonl")
    try:
        invoke(["run", "--map", str(map_dir), "--out", str(out), "--no-progress", "--threads", str(threads),
                "--photos", *map(str, photos), "--mavlink", peer.url])  # fmt: skip
    finally:
        got = peer.close()
    rows = list(csv.DictReader(out.open()))
    fixes = [r for r in rows if r["status"] == "fix"]
    sent = [g for g in got if g["fix_type"] == 3]
    match = len(sent) == len(fixes) and all(
        abs(g["lat"] / 1e7 - float(r["latitude"])) <= 1e-7 and abs(g["lon"] / 1e7 - float(r["longitude"])) <= 1e-7
        for g, r in zip(sent, fixes, strict=False)
    )
    over = [float(r["mavlink_latency_s"]) - float(r["time_s"]) for r in fixes]
    return {"photos": len(rows), "fixes": len(fixes), "sent": len(sent), "match": match, "overhead": over,
            "loc": [float(r["time_s"]) for r in fixes]}  # fmt: skip


def live_part(map_dir: Path, video: Path, truth: list[dict[str, str]], seconds: float, rate: float,
              threads: int) -> dict[str, Any]:  # fmt: skip
    import psutil

    from wildnav.geo import distance_m

    out = OUT / "live.csv"
    peer = Peer(OUT / "peer_live.jsonl")
    rss: list[tuple[float, float]] = []
    stop = threading.Event()

    def sample() -> None:
        proc = psutil.Process()
        while not stop.is_set():
            rss.append((time.monotonic(), proc.memory_info().rss / 2**20))
            stop.wait(5.0)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    t0 = time.monotonic()
    try:
        res = invoke(["run", "--map", str(map_dir), "--out", str(out), "--threads", str(threads), "--camera",
                      str(video), "--rate", str(rate), "--camera-model", "h20t", "--mavlink", peer.url])  # fmt: skip
    finally:
        wall = time.monotonic() - t0
        stop.set()
        got = peer.close()
    rows = list(csv.DictReader(out.open()))
    period = 1.0 / rate
    ages = [float(r["frame_age_s"]) for r in rows]
    loc = [float(r["time_s"]) for r in rows]
    bound_ok = sum(a <= period + (loc[i - 1] if i else 0.0) for i, a in enumerate(ages))
    by_usec = {g["time_usec"]: g for g in got}
    lat_take, lat_sent, errors = [], [], []
    for r in rows:
        if r["status"] != "fix":
            continue
        cap = unix(r["capture_time"])
        g = by_usec.get(round(cap * 1e6)) or min(got, key=lambda g, c=cap: abs(g["time_usec"] / 1e6 - c))
        taken = cap + float(r["frame_age_s"])
        lat_take.append((g["recv"] - taken) - float(r["time_s"]))
        lat_sent.append(float(r["mavlink_latency_s"]) - float(r["frame_age_s"]) - float(r["time_s"]))
        view = truth[view_of(int(r["filename"].split("_")[1]), len(truth))]
        errors.append(distance_m(float(r["longitude"]), float(r["latitude"]), float(view["longitude"]),
                                 float(view["latitude"])))  # fmt: skip
    frames_read = int(res.output.split("camera: ")[1].split(" frames read")[0]) if "camera: " in res.output else 0
    # the video's last frame is taken after the file ended (no newer frame can come): not a live-camera case
    live_ages = ages[:-1] if rows and int(rows[-1]["filename"].split("_")[1]) == frames_read - 1 else ages
    n = len(live_ages)
    first, last = live_ages[: max(1, n // 5)], live_ages[-max(1, n // 5) :]
    ts = [unix(r["capture_time"]) for r in rows[:n]]
    slope = 0.0
    if n >= 3:
        mt, ma = statistics.fmean(ts), statistics.fmean(live_ages)
        var = sum((t - mt) ** 2 for t in ts)
        slope = 60.0 * sum((t - mt) * (a - ma) for t, a in zip(ts, live_ages, strict=True)) / var if var else 0.0
    return {
        "wall": wall, "rows": len(rows), "live_max_age": max(live_ages) if live_ages else 0.0,
        "frames_read": frames_read, "ages": ages, "loc": loc, "bound_ok": bound_ok,
        "age_first": statistics.median(first), "age_last": statistics.median(last), "overhead": lat_take,
        "overhead_sent": lat_sent,
        "slope": slope,
        "errors": errors, "fixes": sum(r["status"] == "fix" for r in rows),
        "sent": sum(g["fix_type"] == 3 for g in got),
        "sources": {(r["heading_source"], r["attitude_source"], r["height_source"]) for r in rows},
        "rss": rss, "period": period,
    }  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=300.0, help="length of the live run (video length)")
    ap.add_argument("--rate", type=float, default=2.0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    os.environ.setdefault("MAVLINK20", "1")
    from wildnav.features import configure_threads

    configure_threads(args.threads)
    load0 = os.getloadavg()[0]
    t_start = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    map_dir, photos, truth = build()
    video = make_video(photos, args.seconds)
    ph = photos_part(map_dir, photos, args.threads)
    lv = live_part(map_dir, video, truth, args.seconds, args.rate, args.threads)
    load1 = os.getloadavg()[0]
    rss = lv["rss"]
    rss_first = statistics.median([v for _, v in rss[: max(1, len(rss) // 5)]]) if rss else float("nan")
    rss_last = statistics.median([v for _, v in rss[-max(1, len(rss) // 5) :]]) if rss else float("nan")
    p = lv["period"]
    rows = [
        ("photos: fixes / GPS_INPUT (fix_type 3) received, in order, lat/lon = CSV to 1e-7",
         f"{ph['fixes']} of {ph['photos']} / {ph['sent']}, {'all equal' if ph['match'] else 'MISMATCH'}",
         "every fix once, equal", "yes" if ph["match"] else "**no**"),
        ("photos: localization time per photo (median / max)",
         f"{statistics.median(ph['loc']):.2f} s / {max(ph['loc']):.2f} s", "", ""),
        ("photos: start of processing -> GPS_INPUT sent, minus localization time (median / p95 / max)",
         f"{1e3 * statistics.median(ph['overhead']):.0f} / {1e3 * pct(ph['overhead'], 95):.0f} / "
         f"{1e3 * max(ph['overhead']):.0f} ms", "<= 50 ms", "yes" if max(ph["overhead"]) <= 0.05 else "**no**"),
        ("live: run length / frames read / frames localized",
         f"{lv['wall']:.0f} s / {lv['frames_read']} / {lv['rows']}", f"5 min at {args.rate:g} Hz",
         "yes" if lv["wall"] >= 300 else f"**no** ({lv['wall'] / 60:.1f} min)"),
        ("live: localization time per frame (median / max)",
         f"{statistics.median(lv['loc']):.2f} s / {max(lv['loc']):.2f} s", "", ""),
        ("live: frame age at localization (median / p99 / max)",
         f"{statistics.median(lv['ages']):.3f} / {pct(lv['ages'], 99):.3f} / {max(lv['ages']):.3f} s",
         f"<= {p:.2f} s + localization time", ""),
        ("live: frame age, max without the video's last frame (taken after the file ended)",
         f"{lv['live_max_age']:.3f} s", f"<= {1.0 / VIDEO_FPS:.2f} s (one source frame) + scheduling", ""),
        ("live: frames within the goal (age <= period + previous localization time)",
         f"{lv['bound_ok']} of {lv['rows']}", "all", "yes" if lv["bound_ok"] == lv["rows"] else "**no**"),
        ("live: median frame age, first fifth -> last fifth of the run; trend (a backlog would grow)",
         f"{lv['age_first']:.3f} s -> {lv['age_last']:.3f} s; {1e3 * lv['slope']:+.1f} ms per minute",
         "no growth", "yes" if lv["age_last"] <= lv["age_first"] + 0.05 and lv["slope"] < 0.01 else "**no**"),
        ("live: RSS, first fifth -> last fifth (median)", f"{rss_first:.0f} MB -> {rss_last:.0f} MB", "flat", ""),
        ("live: frame taken -> GPS_INPUT at the peer, minus localization time (median / p95 / max; max after the "
         "first fix)",
         f"{1e3 * statistics.median(lv['overhead']):.0f} / {1e3 * pct(lv['overhead'], 95):.0f} / "
         f"{1e3 * max(lv['overhead']):.0f} ms; {1e3 * max(lv['overhead'][1:] or [0.0]):.0f} ms", "<= 50 ms",
         "yes" if max(lv["overhead"]) <= 0.05 else "**no**"),
        ("live: fixes over the goal, at the peer / when sent (wildnav's clock: the rest is the peer process "
         "being scheduled late on the loaded machine); the first fix includes creating the track's projection",
         f"{sum(x > 0.05 for x in lv['overhead'])} / {sum(x > 0.05 for x in lv['overhead_sent'])} of "
         f"{len(lv['overhead'])}; first fix {1e3 * lv['overhead_sent'][0]:.0f} ms when sent", "0", ""),
        ("live: frame taken -> GPS_INPUT sent, minus localization time (median / p95 / max after the first fix)",
         f"{1e3 * statistics.median(lv['overhead_sent']):.0f} / {1e3 * pct(lv['overhead_sent'], 95):.0f} / "
         f"{1e3 * max(lv['overhead_sent'][1:] or [0.0]):.0f} ms", "<= 50 ms", ""),
        ("live: fixes / GPS_INPUT received; error to truth (median / max)",
         f"{lv['fixes']} / {lv['sent']}; {statistics.median(lv['errors']):.1f} m / {max(lv['errors']):.1f} m", "",
         ""),
        ("live: heading / attitude / height sources", ", ".join("/".join(s) for s in sorted(lv["sources"])), "mavlink",
         ""),
    ]  # fmt: skip
    table = ["| measure | value | goal | met |", "|---|---|---|---|"]
    table += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    cmd = f"`.venv/bin/python bench/bench_mavlink.py --seconds {args.seconds:g} --rate {args.rate:g} --threads " \
          f"{args.threads}`"  # fmt: skip
    body = "\n".join([
        "How it was measured (bench/bench_mavlink.py): a synthetic world (seed 13, 2800x2400 px at 0.25 m/px) built "
        "into 1400x1200 tiles with real ALIKED caches; 40 views (H20T field of view, 640x480, 100 m, heading 0) "
        "rendered by `wildnav simulate` along a line. The autopilot is the pymavlink peer of tests/mavlink/mavkit.py "
        "in its own process on loopback UDP (HEARTBEAT, ATTITUDE yaw 0, GLOBAL_POSITION_INT 100 m; it logs every "
        "GPS_INPUT on arrival). Photos: `wildnav run --photos` (40 JPEGs with DJI XMP) `--mavlink`. Live: an MJPG "
        f"video of the views (each held {HOLD_S:g} s, along the line and back, {VIDEO_FPS:g} fps) played in real "
        "time by `--camera` at "
        f"`--rate {args.rate:g}` with `--camera-model h20t`, heading and height from the peer.",
        "",
        f"Measured with {cmd} ({args.threads} CPU threads; load average {load0:.1f} at start, {load1:.1f} at end, "
        f"on 2 shared cores; {t_start}). The live run lasted {lv['wall']:.0f} s.",
        "",
        *table,
    ])  # fmt: skip
    print("\n".join(table))
    sys.path.insert(0, str(ROOT))
    from bench.results_md import record_section

    record_section("mavlink", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
