"""Torch against ONNX Runtime (issue 21): the same photos of the real-imagery benchmark localized by each runtime,
each in its own process; fix sets, position and sigma differences, time per photo, and the time to the first fix.

    .venv/bin/python bench/bench_runtime.py                                     # ontario-rural native + fine
    .venv/bin/python bench/bench_runtime.py --areas ontario-rural,changhua-urban --conditions native,fine --views 10
    .venv/bin/python bench/bench_runtime.py --ttff 5 --ttff-only
    .venv/bin/python bench/bench_runtime.py --ttff 5 --ttff-only --ttff-map MAP --ttff-photo PHOTO   # any map
    .venv/bin/python bench/bench_runtime.py --features disk --areas colorado-forest --conditions native --ttff 0

The maps and views are those of ``bench/bench_real.py`` (built on first use, cached under ``bench/out/real/``); the
ONNX models are exported into ``--onnx-dir`` when missing (``wildnav models export``). Per row and runtime, one
worker process (``--worker``; the runtimes' order alternates from row to row) builds the localizer as ``wildnav
run`` does (``build_localizer``: tile index, pyramid levels) and localizes every view; the parent compares. The time
to the first fix is a one-photo ``wildnav run`` measured from the process start to the results CSV holding its row
(polled every 5 ms), alternating the runtimes. Prints the tables; records nothing (bench/RESULTS.md "runtime" quotes
a run). Without the real data it says so and exits 0."""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script
    sys.path.insert(0, str(ROOT))

RUNTIMES = ("torch", "onnx")  # the default --runtimes (torch first: the reference)


def _worker(args: argparse.Namespace) -> int:
    """Localize every view of the plan on ``args.worker``'s runtime; write the outcomes as JSON to ``args.json``."""
    from bench import bench_real as br
    from wildnav.features import configure_threads
    from wildnav.results import truth_for

    configure_threads(args.threads, torch_threads=args.worker == "torch")
    found = br.areas_available()
    out: dict[str, Any] = {"runtime": args.worker, "rows": {}, "load_start": os.getloadavg()[0]}
    for area in args.areas.split(","):
        for cond in args.conditions.split(","):
            spec = br._map_for(area, cond, found[area])
            # built by the parent (ensure_map would load the torch extractor to check the caches)
            info = json.loads((spec.folder / "bench_build.json").read_text())
            kind = {"low": "low", "repro": "repro"}.get(cond, "main")
            vs = br.ensure_views(area, found[area], kind, args.views)
            t0 = time.perf_counter()
            loc = br.make_localizer(spec.folder, args.features, {"runtime": args.worker, "onnx_dir": args.onnx_dir},
                                    info["levels"][args.features])  # fmt: skip
            load_s = time.perf_counter() - t0
            photos = [br.localize_photo(loc, p, truth_for(p.name, vs.truth), no_heading=vs.no_heading[p.name],
                                        no_meta=cond.endswith("nometa")) for p in vs.photos]  # fmt: skip
            out["rows"][f"{area}/{cond}"] = {"photos": photos, "load_s": load_s, "load": os.getloadavg()[0]}
    out["modules"] = {m: m in sys.modules for m in ("torch", "kornia", "onnxruntime")}
    Path(args.json).write_text(json.dumps(out, default=str))
    return 0


def _run_worker(runtime: str, area: str, cond: str, args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    dest = tmp / f"{runtime}-{area}-{cond}.json"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", runtime, "--json", str(dest), "--areas",
           area, "--conditions", cond, "--views", str(args.views), "--threads", str(args.threads),
           "--onnx-dir", str(args.onnx_dir), "--features", args.features]  # fmt: skip
    subprocess.run(cmd, check=True, cwd=ROOT)
    return json.loads(dest.read_text())


def run_workers(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """One worker process per row and runtime, the runtimes' order alternating from row to row (the cores are
    shared: a load change then falls on both alike)."""
    rts = args.runtimes
    results: dict[str, dict[str, Any]] = {rt: {"rows": {}, "loads": [], "modules": {}} for rt in rts}
    plan = [(a, c) for a in args.areas.split(",") for c in args.conditions.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        for i, (area, cond) in enumerate(plan):
            for rt in rts if i % 2 == 0 else rts[::-1]:
                r = _run_worker(rt, area, cond, args, Path(tmp))
                results[rt]["rows"].update(r["rows"])
                results[rt]["loads"].append(r["load_start"])
                results[rt]["modules"] = r["modules"]
    return results


def time_to_first_fix(map_dir: Path, photo: Path, runtime: str, onnx_dir: Path, threads: int,
                      features: str = "aliked") -> tuple[float, str]:
    """Seconds from starting ``wildnav run`` on one photo to its row in the results CSV, and the row's status."""
    wildnav = Path(sys.executable).parent / "wildnav"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "fixes.csv"
        cmd = [str(wildnav), "run", "--map", str(map_dir), "--photos", str(photo), "--out", str(out), "--runtime",
               runtime, "--onnx-dir", str(onnx_dir), "--threads", str(threads), "--no-progress", "--extractor",
               features]  # fmt: skip
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        elapsed, status = float("nan"), "no row"
        while True:
            if out.is_file():
                lines = out.read_text().splitlines()
                if len(lines) >= 2:
                    elapsed, status = time.perf_counter() - t0, lines[1].split(",")[1]
                    break
            if proc.poll() is not None and not out.is_file():
                break
            time.sleep(0.005)
        proc.wait(timeout=120)
    return elapsed, status


def _median(xs: list[float]) -> float | None:
    return statistics.median(xs) if xs else None


def _fmt(v: float | None, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def compare(results: dict[str, dict[str, Any]]) -> tuple[str, dict[str, Any]]:
    """The comparison table (markdown; every runtime against torch, the first) and the totals."""
    from wildnav.geo import distance_m

    rts = list(results)
    ref, others = rts[0], rts[1:]

    def cells(d: dict[str, float | None], digits: int = 2) -> str:
        return ", ".join(_fmt(d[rt], digits) for rt in rts)

    names_rt = ", ".join(rts)
    lines = [f"| area / condition | views | {' | '.join(f'fixes {rt}' for rt in rts)} | same fix set | max position "
             f"diff m | max sigma diff | median s/photo with heading: {names_rt} | without heading: {names_rt} | "
             f"cpu s/photo with heading: {names_rt} | cpu without heading: {names_rt} | localizer built s: "
             f"{names_rt} |", "|---" * (10 + len(rts)) + "|"]
    tot: dict[str, Any] = {"views": 0, "same_set": 0, "rows": 0, "max_pos": 0.0, "max_sigma_rel": 0.0, "fixes": {},
                           "wrong_new": 0}
    times: dict[str, list[float]] = {rt: [] for rt in rts}
    cpu_all: dict[str, list[float]] = {rt: [] for rt in rts}
    for key in results[ref]["rows"]:
        rows = {rt: results[rt]["rows"][key] for rt in rts}
        ph = {rt: {p["name"]: p for p in rows[rt]["photos"]} for rt in rts}
        names = list(ph[ref])
        fixes = {rt: {n for n in names if ph[rt][n]["status"] == "fix"} for rt in rts}
        same = all(fixes[rt] == fixes[ref] for rt in others)
        pos, sig = [], []
        for rt in others:
            for n in fixes[ref] & fixes[rt]:
                a, b = ph[ref][n], ph[rt][n]
                pos.append(distance_m(a["longitude"], a["latitude"], b["longitude"], b["latitude"]))
                if a["sigma_m"] and b["sigma_m"]:
                    sig.append(abs(b["sigma_m"] - a["sigma_m"]) / a["sigma_m"])
            tot["wrong_new"] += sum(1 for n in fixes[rt] - fixes[ref] if (ph[rt][n]["error_m"] or 0) > 50)

        def med(field: str, no_heading: bool, ph: dict[str, Any] = ph, names: list[str] = names
                ) -> dict[str, float | None]:
            return {rt: _median([ph[rt][n][field] for n in names if bool(ph[rt][n]["no_heading"]) == no_heading])
                    for rt in rts}

        for rt in rts:
            times[rt] += [ph[rt][n]["time_s"] for n in names if not ph[rt][n]["no_heading"]]
            cpu_all[rt] += [ph[rt][n]["cpu_s"] for n in names if not ph[rt][n]["no_heading"]]
            tot["fixes"][rt] = tot["fixes"].get(rt, 0) + len(fixes[rt])
        tot["views"] += len(names)
        tot["rows"] += 1
        tot["same_set"] += int(same)
        tot["max_pos"] = max(tot["max_pos"], max(pos, default=0.0))
        tot["max_sigma_rel"] = max(tot["max_sigma_rel"], max(sig, default=0.0))
        lines.append(f"| {key} | {len(names)} | {' | '.join(str(len(fixes[rt])) for rt in rts)} | "
                     f"{'yes' if same else '**no**'} | {_fmt(max(pos, default=None), 3)} | "
                     f"{_fmt(100 * max(sig) if sig else None, 1)} % | {cells(med('time_s', False))} | "
                     f"{cells(med('time_s', True))} | {cells(med('cpu_s', False))} | {cells(med('cpu_s', True))} | "
                     f"{cells({rt: rows[rt]['load_s'] for rt in rts})} |")  # fmt: skip
    tot["median_with_heading"] = {rt: _median(times[rt]) for rt in rts}
    tot["cpu_with_heading"] = {rt: _median(cpu_all[rt]) for rt in rts}
    return "\n".join(lines), tot


def main(argv: list[str] | None = None) -> int:
    from wildnav.features.onnx_models import default_onnx_dir

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--areas", default="ontario-rural", help="comma list of areas of ../shared/data/real/areas")
    ap.add_argument("--conditions", default="native,fine", help="comma list of bench_real conditions")
    ap.add_argument("--views", type=int, default=10, help="views per area and condition")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--features", default="aliked", choices=("aliked", "disk"), help="the maps' features (their "
                    "levels as tilegen build writes them)")
    ap.add_argument("--onnx-dir", type=Path, default=default_onnx_dir(), help="the exported models (exported "
                    "there when missing)")
    ap.add_argument("--ttff", type=int, default=3, help="one-photo `wildnav run`s per runtime for the time to the "
                    "first fix (0: none)")
    ap.add_argument("--ttff-only", action="store_true", help="only the time to the first fix")
    ap.add_argument("--ttff-map", type=Path, help="time to the first fix on this map folder or bundle instead (e.g. "
                    "a 36-tile map of `tilegen build --features aliked --gsd 0.16`), with --ttff-photo")
    ap.add_argument("--ttff-photo", type=Path, help="the one photo of --ttff-map's runs")
    ap.add_argument("--save", type=Path, help="also write each runtime's per-photo outcomes here (torch.json, "
                    "onnx.json)")
    ap.add_argument("--runtimes", default=",".join(RUNTIMES), help="comma list, torch first (the reference): "
                    "torch, onnx, openvino")
    ap.add_argument("--worker", choices=("torch", "onnx", "openvino"), help=argparse.SUPPRESS)
    ap.add_argument("--json", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return _worker(args)
    args.runtimes = [r.strip() for r in args.runtimes.split(",") if r.strip()]
    if args.runtimes[0] != "torch":
        ap.error("--runtimes must start with torch (the reference)")
    from bench import bench_real as br

    if not br.areas_available():
        print(f"no real data at {br.REAL}: nothing to measure")
        return 0
    from wildnav.features.onnx_export import describe, export_models
    from wildnav.features.onnx_models import conf_model_keys
    from wildnav.features.registry import resolve_conf

    keys = conf_model_keys(resolve_conf(args.features))
    print(describe(export_models(args.onnx_dir, variants=(keys[0],) if keys else ())), flush=True)
    found = br.areas_available()
    for area in args.areas.split(","):  # maps and views built here once, with torch, before the timed workers
        for cond in args.conditions.split(","):
            br.ensure_map(br._map_for(area, cond, found[area]), [args.features])
            br.ensure_views(area, found[area], {"low": "low", "repro": "repro"}.get(cond, "main"), args.views)
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load average {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} cores, {args.threads} threads", flush=True)
    if not args.ttff_only:
        results = run_workers(args)
        if args.save:
            args.save.mkdir(parents=True, exist_ok=True)
            for rt, r in results.items():
                (args.save / f"{rt}.json").write_text(json.dumps(r, indent=1, default=str))
        table, tot = compare(results)
        print(table)
        med, cpu = tot["median_with_heading"], tot["cpu_with_heading"]
        print(f"\n{tot['views']} views: fixes {', '.join(f'{rt} {n}' for rt, n in tot['fixes'].items())}; same fix "
              f"set in {tot['same_set']} of {tot['rows']} rows; new wrong fixes (> 50 m) {tot['wrong_new']}; max "
              f"position diff {tot['max_pos']:.3f} m; max sigma diff {100 * tot['max_sigma_rel']:.1f} %; median "
              f"s/photo with heading {', '.join(f'{rt} {_fmt(v)}' for rt, v in med.items())} (cpu "
              f"{', '.join(_fmt(v) for v in cpu.values())})")  # fmt: skip
        for rt in args.runtimes:
            r = results[rt]
            print(f"{rt} workers: load {min(r['loads']):.2f}-{max(r['loads']):.2f} at their starts; modules loaded "
                  f"{r['modules']}")
    if args.ttff:
        if args.ttff_map is not None:
            if args.ttff_photo is None:
                ap.error("--ttff-map needs --ttff-photo")
            map_dir, photo, what = args.ttff_map, args.ttff_photo, f"map {args.ttff_map}"
        else:
            area, cond = args.areas.split(",")[0], args.conditions.split(",")[0]
            map_dir = br._map_for(area, cond, found[area]).folder
            vs = br.ensure_views(area, found[area], {"low": "low", "repro": "repro"}.get(cond, "main"), args.views)
            photo = next(p for p in vs.photos if not vs.no_heading[p.name])
            what = f"{area} {cond} map"
        rts = args.runtimes
        got: dict[str, list[float]] = {rt: [] for rt in rts}
        statuses = set()
        for i in range(args.ttff):
            for rt in (rts if i % 2 == 0 else rts[::-1]):
                s, status = time_to_first_fix(map_dir, photo, rt, args.onnx_dir, args.threads, args.features)
                got[rt].append(s)
                statuses.add((rt, status))
        print(f"\ntime to the first fix (one-photo `wildnav run`, {what}, {photo.name}; process start to "
              f"its CSV row; load average {os.getloadavg()[0]:.2f} at the end):")
        print("| runtime | runs | median s | min s | max s | row status |\n|---|---|---|---|---|---|")
        for rt in rts:
            st = ", ".join(sorted(s for r, s in statuses if r == rt))
            print(f"| {rt} | {len(got[rt])} | {statistics.median(got[rt]):.2f} | {min(got[rt]):.2f} | "
                  f"{max(got[rt]):.2f} | {st} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
