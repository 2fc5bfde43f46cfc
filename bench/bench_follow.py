"""A long ``wildnav run --follow`` (issue 21 item 6): photos copied in at a fixed rate as a camera writes them, the
flight process's RSS and per-photo time at the start and at the end, so that a leak or a slowdown shows.

    .venv/bin/python bench/bench_follow.py                      # 30 minutes at 2 Hz on the demo map's bundle
    .venv/bin/python bench/bench_follow.py --minutes 3 --rate 2  # a short check

Set-up: the demo (``wildnav demo``, made when ``demo/`` is absent); its map packed with its ONNX models
(``tilegen pack``, as the README does for a drone; into ``bench/out/follow/``); a simulated lawn-mower flight over
the demo world, one photo per second of capture time (whole EXIF seconds), as many photos as the run needs (cached).
Then ``wildnav run --map demo.wnav --follow IN --out fixes.csv`` with default options (the runtime is ``auto``: the
bundle's ONNX models), in its own process group, and a camera thread that writes the photos into ``IN`` at
``--rate`` (each as ``NAME.part``, renamed when complete). The flight process's RSS is sampled every 5 s (psutil,
RSS of the process; VmHWM at the end), with its CPU time and the photos done. Per-photo time is the CSV's
``time_s``; CPU time per photo, over the same photos, tells the code's own drift from the machine's. Start and
end are the first and the last ``--window`` minutes (default 5). Prints the table and records it in
bench/RESULTS.md, section "follow".
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script
    sys.path.insert(0, str(ROOT))

from bench.bench_sitl import DEMO_MAP, DEMO_WORLD, ensure_demo  # noqa: E402
from bench.common import load_note, record  # noqa: E402

OUT = ROOT / "bench" / "out" / "follow"
BIN = Path(sys.executable).parent


def ensure_bundle() -> Path:
    """The demo map's bundle with its ONNX models (packed once)."""
    bundle = OUT / "demo.wnav"
    if not bundle.is_file():
        OUT.mkdir(parents=True, exist_ok=True)
        subprocess.run([str(BIN / "tilegen"), "pack", str(DEMO_MAP), "--out", str(bundle), "--models", "onnx"],
                       check=True, cwd=ROOT)  # fmt: skip
    return bundle


def ensure_photos(count: int, width: int) -> list[Path]:
    """``count`` photos of a lawn-mower flight over the demo world, one per second of capture time."""
    from wildnav.simulate import simulate_flight

    folder = OUT / f"photos-{count}-{width}"
    if not (folder / "truth.csv").is_file():
        tmp = folder.with_name(folder.name + ".part")
        shutil.rmtree(tmp, ignore_errors=True)
        simulate_flight(DEMO_WORLD, tmp, count=count, width=width, interval_s=1.0, seed=21)
        tmp.rename(folder)
    return sorted(folder.glob("DJI_*.JPG"))


def camera(photos: list[Path], into: Path, rate: float, stop: threading.Event, sent: list[float]) -> None:
    """Write ``photos`` into ``into`` at ``rate`` per second, each complete before it appears."""
    period = 1.0 / rate
    t0 = time.monotonic()
    for i, src in enumerate(photos):
        if stop.is_set():
            return
        wait = t0 + i * period - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        part = into / f"{src.name}.part"
        shutil.copyfile(src, part)
        part.rename(into / src.name)
        sent.append(time.monotonic() - t0)


def _hwm_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _rows_done(csv_path: Path) -> int:
    """Photos in the flight's CSV so far (it is rewritten atomically after each photo)."""
    try:
        with csv_path.open("rb") as fh:
            return max(sum(1 for _ in fh) - 1, 0)
    except OSError:
        return 0


def _cpu_per_photo(cpu: list[tuple[float, float, int, float]], p0: int, p1: int) -> float:
    """The flight process's CPU seconds per photo over its photos ``p0`` to ``p1`` (the samples that first saw each
    count: the camera's pauses and the follow timeout after the last photo do not count)."""
    a = next((c for c in cpu if c[2] >= p0), None)
    b = next((c for c in cpu if c[2] >= p1), None)
    if a is None or b is None or b[2] <= a[2]:
        return float("nan")
    return (b[1] - a[1]) / (b[2] - a[2])


def run(minutes: float, rate: float, window_min: float, width: int) -> str:
    import psutil

    ensure_demo()
    bundle = ensure_bundle()
    count = int(minutes * 60 * rate)
    photos = ensure_photos(count, width)[:count]
    work = OUT / "run"
    shutil.rmtree(work, ignore_errors=True)
    into = work / "in"
    into.mkdir(parents=True)
    out_csv = work / "fixes.csv"
    load_start = load_note()
    cmd = [str(BIN / "wildnav"), "run", "--map", str(bundle), "--follow", str(into), "--out", str(out_csv),
           "--follow-timeout", "20", "--no-progress"]
    with (work / "stderr.txt").open("w") as err:
        flight = subprocess.Popen(cmd, cwd=work, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    proc = psutil.Process(flight.pid)
    stop, sent = threading.Event(), []
    t_start = time.monotonic()
    samples: list[tuple[float, float]] = []  # (seconds since start, RSS MB)
    cpu: list[tuple[float, float, int, float]] = []  # (seconds, the process's CPU seconds, photos done, load 1 min)
    cam = threading.Thread(target=camera, args=(photos, into, rate, stop, sent), daemon=True)
    try:
        time.sleep(3.0)  # the flight's start (imports, the bundle's models) before the first photo
        cam.start()
        hwm = None
        while flight.poll() is None:
            try:
                now = time.monotonic() - t_start
                samples.append((now, proc.memory_info().rss / 1e6))
                times = proc.cpu_times()
                cpu.append((now, times.user + times.system, _rows_done(out_csv), os.getloadavg()[0]))
                hwm = _hwm_kb(flight.pid) or hwm
            except psutil.Error:
                break
            time.sleep(5.0)
        flight.wait(timeout=60)
    finally:
        stop.set()
        if flight.poll() is None:
            os.killpg(flight.pid, signal.SIGTERM)
            flight.wait(timeout=30)
    with out_csv.open() as fh:
        rows = list(csv.DictReader(fh))
    n = len(rows)
    per_window = int(window_min * 60 * rate)
    first, last = rows[:per_window], rows[-per_window:]

    def med(rs: list[dict[str, str]]) -> float:
        return statistics.median(float(r["time_s"]) for r in rs)

    def fixes(rs: list[dict[str, str]]) -> str:
        return f"{sum(r['status'] == 'fix' for r in rs)}/{len(rs)}"

    span = samples[-1][0] if samples else 0.0
    rss_first = [m for t, m in samples if t <= 60 * window_min]
    rss_last = [m for t, m in samples if t >= span - 60 * window_min]
    with (work / "rss.csv").open("w") as fh:  # the whole trajectory, to tell a plateau from a leak
        fh.write("seconds,rss_mb,cpu_s,photos,load1\n" + "".join(
            f"{t:.1f},{m:.1f},{c[1]:.2f},{c[2]},{c[3]:.2f}\n" for (t, m), c in zip(samples, cpu, strict=True)))
    c1, c2 = _cpu_per_photo(cpu, 0, per_window), _cpu_per_photo(cpu, n - per_window, n)
    tenths = [statistics.median(float(r["time_s"]) for r in rows[i * n // 10:(i + 1) * n // 10] or [{"time_s": 0}])
              for i in range(10)]  # fmt: skip
    cpu_tenths = [_cpu_per_photo(cpu, i * n // 10, (i + 1) * n // 10) for i in range(10)]
    load_tenths = [statistics.mean([c[3] for c in cpu if i * span / 10 <= c[0] < (i + 1) * span / 10] or [0.0])
                   for i in range(10)]  # fmt: skip
    quarter = [statistics.median([m for t, m in samples if q * span / 4 <= t < (q + 1) * span / 4] or [0.0])
               for q in range(4)]
    t1, t2 = med(first), med(last)
    r1, r2 = statistics.median(rss_first), statistics.median(rss_last)
    lines = [
        f"`.venv/bin/python bench/bench_follow.py --minutes {minutes:g} --rate {rate:g}` "
        f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {load_start} at the start, {load_note()} at the "
        f"end; demo map bundle with its ONNX models, `wildnav run --follow` with default options, photos "
        f"{width} px wide)",
        "",
        "| measure | first window | last window | drift | goal |",
        "|---|---|---|---|---|",
        f"| per-photo time, median (`time_s`; {window_min:g} min windows) | {t1:.3f} s | {t2:.3f} s | "
        f"{100 * (t2 - t1) / t1:+.1f} % | <= 10 % |",
        f"| RSS of the flight process, median of 5 s samples | {r1:.0f} MB | {r2:.0f} MB | "
        f"{100 * (r2 - r1) / r1:+.1f} % | <= 10 % |",
        f"| CPU time of the flight process per photo (5 s samples of its user + system time) | {c1:.3f} s | "
        f"{c2:.3f} s | {100 * (c2 - c1) / c1:+.1f} % | |",
        f"| fixes | {fixes(first)} | {fixes(last)} | | |",
        "",
        "| tenth of the run | " + " | ".join(str(i + 1) for i in range(10)) + " |",
        "|---|" + "---|" * 10,
        "| median `time_s` | " + " | ".join(f"{v:.3f}" for v in tenths) + " |",
        "| CPU s per photo | " + " | ".join(f"{v:.3f}" for v in cpu_tenths) + " |",
        "| load average (1 min), mean | " + " | ".join(f"{v:.1f}" for v in load_tenths) + " |",
        "",
        f"Photos written {len(sent)} in {sent[-1] if sent else 0:.0f} s, localized {n}; run {span / 60:.1f} min; "
        f"peak RSS (VmHWM) {(hwm or 0) * 1024 / 1e6:.0f} MB; RSS min / max over the run "
        f"{min(m for _, m in samples):.0f} / {max(m for _, m in samples):.0f} MB; median RSS per quarter of the run "
        f"{' / '.join(f'{q:.0f}' for q in quarter)} MB (every sample: run/rss.csv).",
    ]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=2.0, help="photos per second written by the camera")
    ap.add_argument("--window", type=float, default=5.0, help="minutes at the start and at the end compared")
    ap.add_argument("--width", type=int, default=640, help="photo width (px)")
    ap.add_argument("--no-record", action="store_true", help="print only; leave bench/RESULTS.md alone")
    args = ap.parse_args()
    body = run(args.minutes, args.rate, min(args.window, args.minutes / 3), args.width)
    print(body)
    if not args.no_record:
        record("follow", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
