"""The retry (wildnav.localize.retry): a top-ranked tile the capped match could not fix, matched with everything."""

from __future__ import annotations

import time
from types import SimpleNamespace
from typing import Any

import pytest

from tests.localize.localize_synth import GSD, Raster, render_view, truth_lonlat
from tests.localize.test_localize import CAM, meta_for, pose_at
from wildnav.geo import distance_m
from wildnav.localize import Localizer
from wildnav.localize.config import VerificationConfig
from wildnav.localize.retry import RetryBudget, better
from wildnav.localize.verification import Hypothesis, Verifier

#: the full matcher on 20 tile keypoints: 11 inliers on the right tile, under min_inliers (15); a stand-in for a
#: cross-season tile whose strongest keypoints are not the ones the photo shares
CAPPED = {"fast_verify": False, "match_tile_keypoints": 20}


def _localize(loc: Localizer, raster: Raster, **options: Any):
    pose = pose_at(raster, 0.3, 0.75, 100.0, 40.0, -89.0, 1.0)
    base = loc.config
    try:
        loc.config = base.updated(**options)
        return loc.localize(render_view(raster, CAM, pose), meta_for(pose)), truth_lonlat(raster, pose)
    finally:
        loc.config = base


def test_retry_fixes_the_tile_the_capped_match_could_not(sift_localizer: Localizer, raster: Raster):
    without, _ = _localize(sift_localizer, raster, **CAPPED, retry_top=0)
    assert without.status == "no_fix:few_matches" and without.extra["retried_tiles"] == 0
    r, (lon, lat) = _localize(sift_localizer, raster, **CAPPED)
    assert r.status == "fix" and r.extra["method"] == "retry" and r.extra["retried_tiles"] == 1
    assert r.tile == without.tile  # the same top-ranked tile, matched with all its keypoints
    assert distance_m(r.longitude, r.latitude, lon, lat) <= 2 * GSD
    assert r.confidence >= sift_localizer.config.min_confidence


def test_no_retry_when_the_first_match_fixes(sift_localizer: Localizer, raster: Raster, monkeypatch):
    calls: list[bool] = []
    verify = Verifier.verify

    def counting(self, *args, exhaustive: bool = False, **kw):
        calls.append(exhaustive)
        return verify(self, *args, exhaustive=exhaustive, **kw)

    monkeypatch.setattr(Verifier, "verify", counting)
    r, _ = _localize(sift_localizer, raster)
    assert r.status == "fix" and r.extra["method"] in ("fast", "full")
    assert r.extra["retried_tiles"] == 0 and r.extra["retry_s"] == 0.0
    assert calls and not any(calls)  # no exhaustive match: an easy photo costs what it cost before


def test_no_retry_once_the_budget_is_spent(sift_localizer: Localizer, raster: Raster):
    r, _ = _localize(sift_localizer, raster, **CAPPED, retry_budget_s=0.0)
    assert r.status == "no_fix:few_matches" and r.extra["retried_tiles"] == 0


def _hyp(reason: str | None = "few_matches", inliers: int = 8, restricted: bool = True) -> Hypothesis:
    h = Hypothesis(None, None, 1.0)  # type: ignore[arg-type]  # the budget reads only the outcome
    h.reason, h.inliers, h.restricted = reason, inliers, restricted
    h.tile = SimpleNamespace(id="t")  # type: ignore[assignment]
    return h


def test_retry_is_only_for_restricted_top_ranked_tiles_with_too_few_inliers():
    budget = RetryBudget(VerificationConfig(retry_top=2, retry_max=5, retry_budget_s=10.0))
    assert budget.wants(_hyp(), 0) and budget.wants(_hyp(), 1)
    assert not budget.wants(_hyp(), 2)  # ranked below retry_top
    assert not budget.wants(_hyp(inliers=5), 0)  # below retry_min_inliers: nothing there to grow
    assert not budget.wants(_hyp("degenerate_homography", 0), 0)
    assert not budget.wants(_hyp(None, 80), 0)  # accepted: nothing to retry
    assert not budget.wants(_hyp("outside_tile", 200), 0)  # enough inliers, failed a geometric check
    assert not budget.wants(_hyp(restricted=False), 0)  # the first match saw every keypoint already
    assert not RetryBudget(VerificationConfig(retry_top=0)).wants(_hyp(), 0)


@pytest.mark.parametrize("retry_max", [1, 10])
def test_retries_stop_at_the_count_or_the_time_bound(retry_max: int):
    budget = RetryBudget(VerificationConfig(retry_top=10, retry_max=retry_max, retry_budget_s=0.1))

    def slow() -> Hypothesis:
        time.sleep(0.06)
        return _hyp(inliers=3)

    runs = 0
    while budget.wants(_hyp(), 0) and runs < 20:
        budget.run(_hyp(), slow)
        runs += 1
    assert runs == min(retry_max, 2)  # the second starts at 0.06 s < 0.1 s; none after 0.12 s
    assert budget.count == runs and budget.kept == 0  # 3 inliers do not beat 8


def test_the_better_hypothesis_is_kept():
    assert better(_hyp(None, 20), _hyp("few_matches", 300))  # accepted beats more inliers
    assert better(_hyp("few_matches", 9), _hyp("few_matches", 5))
    assert not better(_hyp("few_matches", 5), _hyp("few_matches", 5))
