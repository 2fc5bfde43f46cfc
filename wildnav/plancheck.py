"""A flown route's measured fixes and gaps, from the ``results.csv`` of ``wildnav run --track``, to set beside the
plan's expected ones (:class:`wildnav.plan.RouteReport`).

The gaps are measured as the plan forecasts them: photos ``interval_s`` apart in the CSV's row order (``wildnav
run`` writes them in capture-time order), the start of the flight counting as a fix (a run of misses from the first
photo is a gap too, as in :func:`wildnav.plan.evaluate`), and a run of ``k`` photos without a fix between two fixes
is ``(k + 1) * interval_s`` seconds without a position. A fix more than ``wrong_m`` from the truth (when the CSV has
an ``error_m``) is counted as a fix and as wrong: the drone would have used it.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from wildnav.errors import InvalidInputError

WRONG_FIX_M = 50.0


@dataclass(frozen=True)
class MeasuredGaps:
    """What a flight's results say: fixes, wrong fixes and the worst gap between fixes."""

    photos: int
    fixes: int
    wrong_fixes: int
    worst_gap_s: float
    worst_gap_photos: tuple[int, int] | None  # (first, last) photo index (0-based) of the worst run of misses

    @property
    def fix_share(self) -> float:
        return self.fixes / self.photos if self.photos else 0.0


def gaps_from_fixes(fixed: Sequence[bool], interval_s: float, *, wrong: int = 0) -> MeasuredGaps:
    """The worst gap of a sequence of photos ``interval_s`` apart, ``fixed[i]`` whether photo ``i`` fixed."""
    if interval_s <= 0:
        raise InvalidInputError(f"the photo interval must be positive, got {interval_s:g}")
    worst, worst_at, run = 0, None, 0
    for i, ok in enumerate(fixed):
        run = 0 if ok else run + 1
        if run > worst:
            worst, worst_at = run, (i - run + 1, i)
    worst_s = (worst + 1) * interval_s if worst else 0.0
    return MeasuredGaps(len(fixed), sum(bool(f) for f in fixed), wrong, worst_s, worst_at)


def measured_gaps(results_csv: str | Path, interval_s: float, *, wrong_m: float = WRONG_FIX_M) -> MeasuredGaps:
    """The fixes and worst gap of a ``wildnav run`` results CSV (its ``status`` column; ``error_m`` for wrong
    fixes), its rows taken as photos ``interval_s`` apart."""
    path = Path(results_csv)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise InvalidInputError(f"{path}: cannot read it: {exc}") from exc
    if rows and "status" not in rows[0]:
        raise InvalidInputError(f"{path}: no status column (not a wildnav run results CSV)")
    fixed = [r["status"] == "fix" for r in rows]
    wrong = sum(1 for r, f in zip(rows, fixed, strict=True) if f and r.get("error_m") and float(r["error_m"]) > wrong_m)
    return gaps_from_fixes(fixed, interval_s, wrong=wrong)
