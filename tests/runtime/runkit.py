"""A small flight localized on one runtime, for the runtime tests' comparisons."""

from __future__ import annotations

import math
from pathlib import Path

from wildnav.accuracy import result_sigma_m
from wildnav.localize import build_localizer, localize_file

Fixes = dict[str, tuple[str, float, float, float]]  # photo -> (status, latitude, longitude, sigma_m)


def flight_fixes(map_dir: Path, extractor: str, photos: list[Path], runtime: str, onnx_dir: Path) -> Fixes:
    """Each photo's outcome with ``extractor``'s localizer on ``runtime`` (the note must name that runtime)."""
    loc, note = build_localizer(map_dir, extractor, runtime=runtime, onnx_dir=onnx_dir)
    assert f"runtime {runtime}" in note
    out = {}
    for p in photos:
        r = localize_file(loc, p)
        sigma = r.extra.get("sigma_m") or (result_sigma_m(r, loc.manifest.gsd_m) if r.is_fix else None)
        out[p.name] = (r.status, r.latitude or math.nan, r.longitude or math.nan, float(sigma or math.nan))
    return out
