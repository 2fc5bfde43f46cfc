"""Flight memory on a 1,000-tile map (issue 21 item 6): the peak RSS of ``wildnav run`` with each runtime.

    .venv/bin/python bench/bench_memory.py                # 40 x 25 grid around the demo map, the demo flight

The map: the demo map's tiles (``wildnav demo``; made when ``demo/`` is absent) in the middle of a 40 x 25 grid at
their true positions, the other cells holding hard links of the same tiles and base ALIKED caches under new ids
and footprints (``bench.bench_scale.assemble_big_map``; the index and the lazily read caches are as large as for
1,000 distinct tiles, which the scale benchmark measures for recall: bench/RESULTS.md "scale"). ``tilegen index``,
then ``tilegen pack`` with its ONNX models. Each run is a fresh process, as the README runs it: ``wildnav run --map
map1000.wnav`` (default options: the runtime is ``auto``, the bundle's ONNX models) and ``wildnav run --map map1000
--runtime torch`` (the map folder), alternating, ``--repeats`` times each. Peak RSS is the child's ``ru_maxrss``
(``os.wait4``); beside it the peaks of its anonymous and file-backed parts (``RssAnon``, ``RssFile`` of
``/proc/PID/status``, sampled every 10 ms). The same bundle on the same machine peaked at 478 MB once and
at 430-434 MB an hour later (bench/RESULTS.md "runtime", session 7): compare rows measured side by side.
Prints the table and records it in bench/RESULTS.md, section "memory".
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script
    sys.path.insert(0, str(ROOT))

from bench.bench_sitl import DEMO, DEMO_MAP, ensure_demo  # noqa: E402
from bench.common import load_note, record  # noqa: E402

OUT = ROOT / "bench" / "out" / "memory"
BIN = Path(sys.executable).parent


def ensure_map(grid: tuple[int, int], codec: str | None = None) -> tuple[Path, Path]:
    """The assembled map folder (with its tile index, ``tilegen index --codec codec`` when given) and its bundle
    (with the ONNX models)."""
    import bench.bench_scale as bs
    from wildnav.mapformat import MapFolder

    name = f"map{grid[0] * grid[1]}" + (f"_{codec}" if codec else "")
    folder = OUT / name
    bundle = OUT / f"{name}.wnav"
    if not bundle.is_file():
        bs.OUT = OUT
        demo = MapFolder(DEMO_MAP)
        copies = -(-grid[0] * grid[1] // len(demo.load().tiles))
        bs.assemble_big_map(demo, [demo] * copies, name=name, grid=grid)
        codec_args = ["--codec", codec] if codec else []
        subprocess.run([str(BIN / "tilegen"), "index", "--map", str(folder), "--extractor", "aliked", *codec_args],
                       check=True)  # fmt: skip
        subprocess.run([str(BIN / "tilegen"), "pack", str(folder), "--out", str(bundle), "--models", "onnx",
                        "--no-load-check"], check=True)  # fmt: skip
    return folder, bundle


class Run(NamedTuple):
    """One ``wildnav run`` process: peak RSS and the peaks of its anonymous and file-backed parts (MB)."""

    rss: float
    anon: float
    file: float
    wall: float
    median_s: float
    fixes: int


def sample_rss(pid: int, peaks: dict[str, float], stop: threading.Event) -> None:
    """Track the peaks of ``RssAnon`` and ``RssFile`` (MB) of ``pid`` until ``stop`` is set or it exits."""
    path = Path(f"/proc/{pid}/status")
    while not stop.is_set():
        try:
            fields = dict(line.split(":", 1) for line in path.read_text().splitlines() if ":" in line)
        except OSError:
            return
        for key in ("RssAnon", "RssFile"):
            if key in fields:
                peaks[key] = max(peaks.get(key, 0.0), int(fields[key].split()[0]) / 1e3)
        stop.wait(0.01)


def run_once(args: list[str], out_csv: Path) -> Run:
    """One ``wildnav run`` process, as the README runs it."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([str(BIN / "wildnav"), "run", *args, "--out", str(out_csv), "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=OUT)  # fmt: skip
    peaks: dict[str, float] = {}
    stop = threading.Event()
    sampler = threading.Thread(target=sample_rss, args=(proc.pid, peaks, stop), daemon=True)
    sampler.start()
    _, status, usage = os.wait4(proc.pid, 0)
    stop.set()
    sampler.join()
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"wildnav run {' '.join(args)} exited {proc.returncode}")
    with out_csv.open() as fh:
        rows = list(csv.DictReader(fh))
    return Run(usage.ru_maxrss / 1e3, peaks.get("RssAnon", 0.0), peaks.get("RssFile", 0.0), wall,
               statistics.median(float(r["time_s"]) for r in rows), sum(r["status"] == "fix" for r in rows))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", default="40x25", help="COLSxROWS of the assembled map")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--codec", help="the tile index's codec (tilegen index --codec; default: tilegen's default)")
    ap.add_argument("--no-record", action="store_true")
    a = ap.parse_args()
    grid = tuple(int(v) for v in a.grid.lower().split("x"))
    ensure_demo()
    folder, bundle = ensure_map((grid[0], grid[1]), a.codec)
    photos = str(DEMO / "flight")
    load_start = load_note()
    runs: dict[str, list[Run]] = {"onnx": [], "torch": []}
    for i in range(a.repeats):
        for rt in (("onnx", "torch") if i % 2 == 0 else ("torch", "onnx")):
            args = ["--map", str(bundle), "--photos", photos] if rt == "onnx" else \
                ["--map", str(folder), "--photos", photos, "--runtime", "torch"]
            runs[rt].append(run_once(args, OUT / f"{rt}.csv"))
            print(rt, runs[rt][-1], flush=True)
    n_tiles = grid[0] * grid[1]
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    codec_flag = f" --codec {a.codec}" if a.codec else ""
    lines = [f"`.venv/bin/python bench/bench_memory.py --grid {a.grid}{codec_flag}` ({when}; "
             f"{load_start} at the start, {load_note()} at the end; {n_tiles}-tile map with its tile index, the demo "
             f"flight's 15 photos, each run a fresh process)", "",
             "| runtime | command | peak RSS (median of runs) | of it anonymous / file-backed, peaks | wall s | "
             "median s/photo | fixes | goal |",
             "|---|---|---|---|---|---|---|---|"]
    for rt, cmd in (("onnx", f"`wildnav run --map {bundle.name}` (default: auto -> the bundle's ONNX models)"),
                    ("torch", f"`wildnav run --map {folder.name} --runtime torch`")):
        rs = runs[rt]
        lines.append(f"| {rt} | {cmd} | {statistics.median(r.rss for r in rs):.0f} MB "
                     f"({', '.join(f'{r.rss:.0f}' for r in rs)}) | {statistics.median(r.anon for r in rs):.0f} / "
                     f"{statistics.median(r.file for r in rs):.0f} MB | {statistics.median(r.wall for r in rs):.1f} | "
                     f"{statistics.median(r.median_s for r in rs):.3f} | {rs[0].fixes}/15 | "
                     f"{'<= 400 MB' if rt == 'onnx' else ''} |")
    body = "\n".join(lines)
    print(body)
    if not a.no_record:
        record("memory", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
