"""Behaviour check for refactors (issue 19): record a checkout's outputs, then compare two recordings.

    .venv/bin/python bench/compare_outputs.py record --out /tmp/before    # from the checkout under test
    .venv/bin/python bench/compare_outputs.py compare /tmp/before /tmp/after

``record`` runs the code of the checkout this script lies in (its root goes first on ``sys.path`` and into
``PYTHONPATH`` for the child processes): the offline demo (``wildnav demo``, a fresh folder), bench/bench_real.py
(``run_real``, nothing recorded to bench/RESULTS.md) and bench/bench_accuracy.py (``main --no-record
--no-merge``), and writes one row per photo of each to ``demo_results.csv``, ``real_rows.csv`` and
``accuracy_rows.csv`` (floats as ``repr``), with ``record.json`` (commit, command line, durations, row counts).
bench_real and bench_accuracy reuse the maps and views cached under the checkout's ``bench/out/``: for a
refactor of the map builder, run ``record`` with ``bench/out/real`` and ``bench/out/accuracy`` absent
(``record.json`` lists the cache folders present at the start).

``compare`` compares the three files row by row (matched on their key columns), ignoring the time columns of
``TIME_COLUMNS``; it prints each differing row with its differing columns and exits 1 on any difference.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
elif sys.path[0] != str(ROOT):
    sys.path.remove(str(ROOT))
    sys.path.insert(0, str(ROOT))

# The default bench_real scope (the after-run must use the same): every area, these conditions (bench_real's all
# but fine-nometa and repro), 6 views each (bench_real's default 10): about 45 min on 2 shared cores, maps built.
REAL_CONDITIONS = ("native", "fine", "degraded", "low", "nometa", "cross")
REAL_VIEWS = 6
REAL_REPRO_VIEWS = 20
FILES = {"demo": "demo_results.csv", "real": "real_rows.csv", "accuracy": "accuracy_rows.csv"}
KEYS = {  # the columns that name a row of each file
    "demo": ("filename",),
    "real": ("area", "condition", "extractor", "photo"),
    "accuracy": ("map", "condition", "localizer", "photo"),
}
# Columns that are wall/CPU times (or hold them): never compared.
TIME_COLUMNS = frozenset({
    "time_s",  # demo results.csv, real and accuracy rows: wall seconds of the call
    "cpu_s",  # real: CPU seconds of the process
    "stage_s",  # real: seconds per localizer stage (JSON)
    "stages_s",  # accuracy: seconds per bench stage (JSON)
    "frame_age_s", "mavlink_latency_s",  # live columns of results.csv (absent from the demo's)
    "elapsed_s", "seconds", "duration_s", "ms",
})

REAL_COLUMNS = ("area", "condition", "extractor", "photo", "map", "levels", "no_heading", "status", "latitude",
                "longitude", "heading_deg", "confidence", "inliers", "tile", "level", "verified_tiles", "sigma_m",
                "error_m", "guess_latitude", "guess_longitude", "guess_error_m", "matches", "inlier_ratio",
                "second_ratio", "scale_error", "rank_score", "message", "time_s", "cpu_s", "stage_s")
ACCURACY_COLUMNS = ("map", "condition", "localizer", "photo", "map_tiles", "status", "latitude", "longitude",
                    "heading_deg", "confidence", "inliers", "tile", "sigma_m", "error_m", "guess_latitude",
                    "guess_longitude", "guess_error_m", "matches", "message", "time_s", "stages_s")


# ---------------------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------------------


def cell(v: Any) -> str:
    """One value as text that round-trips: floats by ``repr``, None empty, containers as sorted JSON."""
    import numpy as np

    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, (dict, list, tuple)):
        return json.dumps(v, sort_keys=True, default=lambda o: float(o) if isinstance(o, np.floating) else str(o))
    return str(v)


def write_rows(path: Path, columns: Iterable[str], rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(columns)
        w.writerows([cell(r.get(c)) for c in columns] for r in rows)


def result_fields(res: Any) -> dict[str, Any]:
    """The outcome fields of a LocalizationResult."""
    keys = ("status", "latitude", "longitude", "heading_deg", "confidence", "inliers", "tile", "error_m",
            "guess_latitude", "guess_longitude", "guess_error_m", "matches", "inlier_ratio", "second_ratio",
            "scale_error", "rank_score", "message")
    out = {k: getattr(res, k, None) for k in keys}
    out["sigma_m"] = getattr(res, "sigma_m", None) or res.extra.get("sigma_m")
    return out


# ---------------------------------------------------------------------------------------------------------
# record
# ---------------------------------------------------------------------------------------------------------


def record_demo(out: Path, threads: int) -> int:
    """``wildnav demo`` in a fresh folder (child process, the checkout's code); copies its results.csv."""
    with tempfile.TemporaryDirectory(prefix="wildnav-demo-") as tmp:
        code = ("import wildnav; print('wildnav imported from', wildnav.__file__, flush=True); "
                "from wildnav.cli import main; main()")
        cmd = [sys.executable, "-c", code, "demo", "--out", tmp, "--no-plots", "--threads", str(threads)]
        with (out / "demo.log").open("w") as log:
            subprocess.run(cmd, cwd=ROOT, check=True, stdout=log, stderr=subprocess.STDOUT)
        shutil.copyfile(Path(tmp) / "results.csv", out / FILES["demo"])
    with (out / FILES["demo"]).open() as fh:
        return sum(1 for _ in csv.DictReader(fh))


class _Capturing:
    """A localizer proxy that keeps every result it returns, in call order."""

    def __init__(self, inner: Any, sink: list[Any]) -> None:
        self._inner, self._sink = inner, sink

    def localize(self, *a: Any, **k: Any) -> Any:
        res = self._inner.localize(*a, **k)
        self._sink.append(res)
        return res

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


def record_real(out: Path, areas: list[str] | None, conditions: list[str], views: int, repro_views: int,
                extractors: list[str] | None) -> int:
    """bench_real's ``run_real`` (no RESULTS.md, no saved rows); one row per view, in run order."""
    import bench.bench_real as br

    results: list[Any] = []
    make = br.make_localizer
    br.make_localizer = lambda *a, **k: _Capturing(make(*a, **k), results)
    try:
        rows = br.run_real(None, areas=areas, conditions=conditions, views=views, repro_views=repro_views,
                           extractors=extractors)
    finally:
        br.make_localizer = make
    recs: list[dict[str, Any]] = []
    it = iter(results)
    for row in rows:
        for p in row.photos:
            res = next(it)
            if res.filename != p["name"]:
                raise RuntimeError(f"result {res.filename} paired with view {p['name']}")
            rec = {"area": row.area, "condition": row.condition, "extractor": row.extractor, "photo": p["name"],
                   "map": row.map, "levels": sorted(row.levels), **result_fields(res)}
            rec.update({k: p.get(k) for k in ("no_heading", "level", "verified_tiles", "sigma_m", "error_m",
                                               "guess_error_m", "inliers", "status", "time_s", "cpu_s", "stage_s")})
            recs.append(rec)
    if next(it, None) is not None:
        raise RuntimeError("more localizer results than views")
    write_rows(out / FILES["real"], REAL_COLUMNS, recs)
    return len(recs)


def record_accuracy(out: Path, argv: list[str]) -> int:
    """bench_accuracy's ``main`` (``--no-record --no-merge``) with every photo's result captured (ours and the
    original algorithm's), one row per photo and localizer, in run order."""
    import bench.bench_accuracy as ba
    import wildnav.baseline as wb

    recs: list[dict[str, Any]] = []
    tiles: dict[str, int] = {}

    def row(who: str, path: Path, res: Any, total: float, stages: dict[str, float] | None) -> None:
        recs.append({"map": path.parent.parent.name, "condition": path.parent.name.removeprefix("flight_"),
                     "localizer": who, "photo": path.name, "res": res, "time_s": total, "stages_s": stages})

    timed = ba.localize_timed

    def localize_timed(*a: Any, **k: Any) -> Any:  # (loc, clock, path) or (loc, path): whatever bench_accuracy's
        res, st, total = timed(*a, **k)
        row("ours", next(v for v in (*a, *k.values()) if isinstance(v, Path)), res, total, dict(st))
        return res, st, total

    evaluate = ba.evaluate

    def evaluate_(spec: Any, *a: Any, **k: Any) -> Any:
        rows, speed = evaluate(spec, *a, **k)
        tiles[spec.name] = speed["tiles"]
        return rows, speed

    base_cls = wb.BaselineLocalizer

    class Baseline(base_cls):  # type: ignore[misc,valid-type]
        def localize(self, image_or_path: Any, *a: Any, **k: Any) -> Any:
            t0 = time.perf_counter()
            res = super().localize(image_or_path, *a, **k)
            if not isinstance(image_or_path, (str, Path)):
                raise RuntimeError("bench_accuracy's baseline was given an image, not a path: its row has no name")
            row("baseline", Path(image_or_path), res, time.perf_counter() - t0, None)
            return res

    ba.localize_timed, ba.evaluate, wb.BaselineLocalizer = localize_timed, evaluate_, Baseline
    try:
        rc = ba.main(["--no-record", "--no-merge", *argv])
    finally:
        ba.localize_timed, ba.evaluate, wb.BaselineLocalizer = timed, evaluate, base_cls
    if rc != 0:
        raise RuntimeError(f"bench_accuracy exited {rc} (a map failed)")
    for r in recs:
        r.update(result_fields(r.pop("res")), map_tiles=tiles.get(r["map"]))
    write_rows(out / FILES["accuracy"], ACCURACY_COLUMNS, recs)
    return len(recs)


def _split(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return ""


def cmd_record(args: argparse.Namespace) -> int:
    import wildnav

    where = Path(wildnav.__file__).resolve()
    print(f"wildnav imported from {where}", flush=True)
    if ROOT not in where.parents:
        print(f"error: wildnav is not the checkout's ({ROOT})", file=sys.stderr)
        return 2
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    from wildnav.features import configure_threads

    configure_threads(args.threads)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("bench").setLevel(logging.INFO)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    caches = [str(p.relative_to(ROOT)) for p in (ROOT / "bench" / "out" / n for n in ("real", "accuracy"))
              if p.exists()]
    info: dict[str, Any] = {
        "root": str(ROOT), "wildnav": str(where), "commit": _git("rev-parse", "HEAD").strip(),
        "dirty": _git("status", "--porcelain", "--untracked-files=no").splitlines(),
        "command": shlex.join([sys.executable, *sys.argv]), "threads": args.threads,
        "caches_at_start": caches, "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "args": vars(args), "durations_s": {}, "rows": {},
    }
    prev = json.loads((out / "record.json").read_text()) if (out / "record.json").is_file() else {}
    skipped = {"demo": args.skip_demo, "real": args.skip_real, "accuracy": args.skip_accuracy}
    kept = [n for n in FILES if skipped[n] and n in prev.get("rows", {})]
    if kept:  # files of an earlier record into the same folder, kept: its record alongside
        info.update(kept_from_earlier=kept, earlier_record=prev)
        info["rows"] = {n: prev["rows"][n] for n in kept}
        info["durations_s"] = {n: prev["durations_s"][n] for n in kept if n in prev.get("durations_s", {})}
    accuracy_argv = ["--threads", str(args.threads), *shlex.split(args.accuracy_args)]
    parts: list[tuple[str, Callable[[], int]]] = [
        ("demo", lambda: record_demo(out, args.threads)),
        ("real", lambda: record_real(
            out, _split(args.real_areas) or None, _split(args.real_conditions), args.real_views,
            args.real_repro_views, _split(args.real_extractors) or None)),
        ("accuracy", lambda: record_accuracy(out, accuracy_argv)),
    ]
    for name, fn in parts:
        if skipped[name]:
            continue
        t0 = time.perf_counter()
        print(f"record {name} ...", flush=True)
        info["rows"][name] = fn()
        info["durations_s"][name] = round(time.perf_counter() - t0, 1)
        print(f"record {name}: {info['rows'][name]} rows in {info['durations_s'][name]:.0f} s", flush=True)
        (out / "record.json").write_text(json.dumps(info, indent=1) + "\n")
    (out / "record.json").write_text(json.dumps(info, indent=1) + "\n")
    return 0


# ---------------------------------------------------------------------------------------------------------
# compare
# ---------------------------------------------------------------------------------------------------------


def _read(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as fh:
        r = csv.DictReader(fh)
        return list(r.fieldnames or []), list(r)


def compare_file(name: str, before: Path, after: Path) -> int:
    """Prints the differences of one file; returns how many rows (or headers) differ."""
    fb, fa = before / FILES[name], after / FILES[name]
    if not fb.is_file() and not fa.is_file():
        print(f"{FILES[name]}: absent from both, skipped")
        return 0
    if not fb.is_file() or not fa.is_file():
        print(f"{FILES[name]}: only in {'before' if fb.is_file() else 'after'}")
        return 1
    (cols_b, rows_b), (cols_a, rows_a) = _read(fb), _read(fa)
    diffs = 0
    cols = [c for c in cols_b if c not in TIME_COLUMNS]
    extra = [c for c in cols_a if c not in cols_b and c not in TIME_COLUMNS]
    missing = [c for c in cols if c not in cols_a]
    if extra or missing:
        print(f"{FILES[name]}: columns only before {missing}, only after {extra}")
        diffs += 1

    def keyed(rows: list[dict[str, str]]) -> dict[tuple[str, ...], dict[str, str]]:
        out: dict[tuple[str, ...], dict[str, str]] = {}
        for r in rows:
            k = tuple(r.get(c, "") for c in KEYS[name])
            out[k if k not in out else (*k, f"#{len(out)}")] = r
        return out

    kb, ka = keyed(rows_b), keyed(rows_a)
    if list(kb) != [k for k in ka if k in kb]:
        print(f"{FILES[name]}: the rows common to both come in another order")
        diffs += 1
    same = 0
    for k, rb in kb.items():
        ra = ka.get(k)
        if ra is None:
            print(f"  {'/'.join(k)}: only before")
            diffs += 1
            continue
        bad = [c for c in cols if c in ra and rb[c] != ra[c]]
        if bad:
            diffs += 1
            print(f"  {'/'.join(k)}: " + "; ".join(f"{c} {rb[c]!r} -> {ra[c]!r}" for c in bad))
        else:
            same += 1
    for k in ka:
        if k not in kb:
            print(f"  {'/'.join(k)}: only after")
            diffs += 1
    common = sum(k in ka for k in kb)
    print(f"{FILES[name]}: {len(rows_b)} rows before, {len(rows_a)} after; {common} compared, {same} identical "
          f"(ignoring {sorted(TIME_COLUMNS & (set(cols_b) | set(cols_a)))})")
    return diffs


def cmd_compare(args: argparse.Namespace) -> int:
    before, after = Path(args.before), Path(args.after)
    diffs = {name: compare_file(name, before, after) for name in FILES}
    bad = {k: v for k, v in diffs.items() if v}
    print("identical" if not bad else f"DIFFERENT: {bad}")
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    rec = sub.add_parser("record", help="run the demo, bench_real and bench_accuracy; write their per-photo rows")
    rec.add_argument("--out", required=True, help="folder for the recorded files")
    rec.add_argument("--real-areas", default="", help="comma list (default: every area of ../shared/data/real)")
    rec.add_argument("--real-conditions", default=",".join(REAL_CONDITIONS), help="comma list of bench_real's")
    rec.add_argument("--real-views", type=int, default=REAL_VIEWS, help="views per area and condition")
    rec.add_argument("--real-repro-views", type=int, default=REAL_REPRO_VIEWS, help="views of the repro condition")
    rec.add_argument("--real-extractors", default="", help="comma list (default: bench_real's)")
    rec.add_argument("--accuracy-args", default="", help="more bench_accuracy arguments, e.g. '--quick'")
    rec.add_argument("--skip-demo", action="store_true")
    rec.add_argument("--skip-real", action="store_true")
    rec.add_argument("--skip-accuracy", action="store_true")
    rec.add_argument("--threads", type=int, default=2)
    cmp_ = sub.add_parser("compare", help="compare two recordings; exit 1 on any difference")
    cmp_.add_argument("before")
    cmp_.add_argument("after")
    args = ap.parse_args(argv)
    return cmd_record(args) if args.cmd == "record" else cmd_compare(args)


if __name__ == "__main__":
    sys.exit(main())
