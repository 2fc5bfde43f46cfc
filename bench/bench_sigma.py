"""How honest is ``sigma_m``: per set, the share of fix errors within 2 sigma and the largest error / sigma.

    .venv/bin/python bench/bench_sigma.py --areas ontario-rural,changhua-urban --conditions native,nometa,degraded
    .venv/bin/python bench/bench_sigma.py --conditions cross --extractors aliked,disk

The views, maps and localizer are bench_real's (``run_real``: cached under ``bench/out/real/``); nothing is
recorded. A set is one (area, condition, extractor); wrong = a fix more than 50 m off (bench_real's). ``sigma_m``
is radial (DRMS): a round 2-D Gaussian error holds 98 % of the fixes within 2 sigma, and the largest of ``n``
errors is about sqrt(ln n) sigma.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script
    sys.path.insert(0, str(ROOT))

from bench.bench_real import run_real  # noqa: E402
from bench.common import WRONG_M  # noqa: E402


def set_stats(photos: list[dict[str, Any]]) -> dict[str, Any]:
    """Views, fixes, wrong fixes, fixes within 2 sigma (of those with a sigma) and the largest error / sigma."""
    fixes = [p for p in photos if p["status"] == "fix" and p["error_m"] is not None]
    rated = [p for p in fixes if p["sigma_m"]]
    ratios = [p["error_m"] / p["sigma_m"] for p in rated]
    return {"views": len(photos), "fixes": len(fixes), "wrong": sum(p["error_m"] > WRONG_M for p in fixes),
            "rated": len(rated), "within_2sigma": sum(r <= 2.0 for r in ratios),
            "max_ratio": max(ratios) if ratios else None}


def format_rows(rows: list[Any]) -> str:
    out = ["| set | fixes | wrong (> 50 m) | within 2 sigma | max error/sigma |", "|---|---|---|---|---|"]
    for r in rows:
        s = set_stats(r.photos)
        cov = f"{s['within_2sigma']}/{s['rated']}" if s["rated"] else "-"
        mx = "-" if s["max_ratio"] is None else f"{s['max_ratio']:.2f}"
        out.append(f"| {r.area} {r.condition} ({r.extractor}) | {s['fixes']}/{s['views']} | {s['wrong']} | {cov} "
                   f"| {mx} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--areas", default="", help="comma list (default: every area)")
    ap.add_argument("--conditions", default="native,nometa,degraded", help="comma list of bench_real's conditions")
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--extractors", default="aliked", help="comma list (no combinations); the first runs every "
                    "condition, every one runs degraded and cross (bench_real)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    from wildnav.features import configure_threads

    configure_threads(args.threads)
    areas = [a for a in args.areas.split(",") if a] or None
    rows = run_real(None, areas=areas, conditions=[c for c in args.conditions.split(",") if c], views=args.views,
                    extractors=[e for e in args.extractors.split(",") if e],
                    on_row=lambda row: print(format_rows([row]).splitlines()[-1], flush=True))
    print(format_rows(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
