"""Decision: when the verified hypotheses settle a photo, and whether the best one is a fix.

:func:`skippable` lets the localizer stop verifying early; :func:`decide` picks the best hypothesis, compares it
with the best disagreeing one (the ambiguity check), and gives the calibrated confidence
(:mod:`wildnav.confidence`): below ``min_confidence`` the status is ``no_fix:low_confidence`` and the best guess
is kept in the result.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from wildnav.acceptance import AcceptanceConfig, footprint_scale, project
from wildnav.confidence import confidence, confidence_features, model_for
from wildnav.geo import GEOD
from wildnav.localize.config import DecisionConfig
from wildnav.localize.ranking import TileScore
from wildnav.localize.result import FIX, LocalizationResult, MatchDetail, Prior
from wildnav.localize.verification import Hypothesis
from wildnav.mapformat import TileRecord

#: A skipped candidate and the proxy of its second ratio (its rank score / the fix's; None: it agrees).
Skipped = tuple[TileScore, float | None]


def skippable(
    hyps: list[Hypothesis],
    rest: Sequence[TileScore],
    tiles: Mapping[str, TileRecord],
    config: DecisionConfig,
    prior: Prior | None = None,
) -> list[Skipped] | None:
    """Whether the remaining candidates ``rest`` can be left unverified, given the hypotheses verified so far.

    Only after an accepted hypothesis ``A``, and only when every remaining tile is either (a) a tile whose
    footprint contains A's ground point (an overlapping tile shows the same ground: its hypothesis would
    agree, and agreeing hypotheses never enter the ambiguity check), or (b) ranked at most
    ``early_stop_rank_ratio`` x A's ranking score: it then counts in the ambiguity check and the confidence
    as a disagreeing hypothesis with ``rank score / A's rank score`` x A's inliers. That proxy is
    conservative: a tile sharing few descriptors with the photo gets far fewer LightGlue inliers still. When A has
    at least ``early_stop_strong_inliers`` inliers, (b)'s ratio is ``early_stop_strong_rank_ratio``: on the
    real-imagery benchmark such an A was never wrong, and no tile ranked 0.5-1.0 x its score that was verified
    after it was accepted elsewhere (bench/RESULTS.md "runtime").
    Along a tracked flight (``prior.predicted``), every remaining tile is skipped as agreeing once A lies
    within ``early_stop_track_sigmas`` x the prediction's sigma (and ``early_stop_track_max_m``) of the
    predicted position: the track gate would accept A, and a wrong match landing there by chance is rare.
    Returns the skipped tiles with their proxy second ratio (``None`` for (a)), or ``None``: verify on.
    """
    accepted = [h for h in hyps if h.reason is None and h.lonlat is not None]
    if not accepted or not rest:
        return [] if accepted else None
    best = max(accepted, key=lambda h: (h.inliers, h.rank_score))
    if best.rank_score <= 0 or best.lonlat is None:
        return None
    lon, lat = best.lonlat
    if prior is not None and prior.predicted is not None and config.early_stop_track_max_m > 0:
        plat, plon, psigma = prior.predicted
        d = GEOD.inv(lon, lat, plon, plat)[2]
        if d <= min(config.early_stop_track_sigmas * psigma, config.early_stop_track_max_m):
            return [(s, None) for s in rest]
    ratio = config.early_stop_rank_ratio
    if 0 < config.early_stop_strong_inliers <= best.inliers:  # a strong fix: weaker tiles never verified elsewhere
        ratio = max(ratio, config.early_stop_strong_rank_ratio)
    out: list[Skipped] = []
    for s in rest:
        if tiles[s.tile].contains(lon, lat):
            out.append((s, None))
        elif s.score <= ratio * best.rank_score:
            out.append((s, s.score / best.rank_score))
        else:
            return None
    return out


def decide(
    name: str,
    hyps: list[Hypothesis],
    config: DecisionConfig,
    acceptance: AcceptanceConfig,
    matcher_type: str,
    skipped: Sequence[Skipped] = (),
) -> LocalizationResult:
    """The result for photo ``name`` from its verified hypotheses (and the candidates left unverified)."""
    accepted = [h for h in hyps if h.reason is None]
    pool = accepted or [h for h in hyps if h.lonlat is not None] or hyps
    best = max(pool, key=lambda h: (h.inliers, h.rank_score))
    second: float = 0
    if best.lonlat is not None and best.reason is None:  # unverified tiles (early stop): conservative proxy
        for _, proxy in skipped:
            if proxy is not None:
                second = max(second, proxy * best.inliers)
    if best.lonlat is not None:
        for h in hyps:
            if h is best or h.lonlat is None or h.reason == "degenerate_homography":
                continue
            d = GEOD.inv(best.lonlat[0], best.lonlat[1], h.lonlat[0], h.lonlat[1])[2]
            if d > acceptance.agree_m:
                second = max(second, h.inliers)
    second_ratio = second / best.inliers if best.inliers else 0.0
    scale_err = float("nan")
    if best.h is not None:
        hh, ww = best.view.image.shape[:2]
        scale_err = footprint_scale(best.h, ww, hh) / best.view.expected_scale
    ratio = best.inliers / best.matches if best.matches else 0.0
    coefs, intercept = model_for(matcher_type)
    conf = confidence(confidence_features(best.inliers, ratio, second_ratio, scale_err), coefs, intercept)
    reason = best.reason
    if reason is None and second_ratio > acceptance.max_second_ratio:
        reason = "ambiguous"
    if reason in ("few_matches", "degenerate_homography"):
        conf = min(conf, 0.0)
    if reason is None and conf < config.min_confidence:
        reason = "low_confidence"
    res = LocalizationResult(
        name,
        FIX if reason is None else f"no_fix:{reason}",
        confidence=round(conf, 4),
        inliers=best.inliers,
        tile=best.tile.id,
        matches=best.matches,
        inlier_ratio=ratio,
        second_ratio=second_ratio,
        scale_error=scale_err,
        rank_score=best.rank_score,
    )
    res.extra["method"] = best.method  # how its match was found: fast, full or retry (verification.Hypothesis)
    if best.lonlat is not None:
        res.guess_longitude, res.guess_latitude = best.lonlat
        res.heading_deg = best.heading_deg
        if reason is None:
            res.longitude, res.latitude = best.lonlat
    if best.h is not None and best.inlier_mask is not None:
        res.detail = match_detail(best)
        lon, lat = best.tile.pixel_to_lonlat(res.detail.footprint_tile_px[:, 0], res.detail.footprint_tile_px[:, 1])
        if np.all(np.isfinite(lon)) and np.all(np.isfinite(lat)):
            res.footprint_lonlat = [(float(a), float(b)) for a, b in zip(lon, lat, strict=True)]
    return res


def match_detail(h: Hypothesis) -> MatchDetail:
    """The plot-ready view of a verified hypothesis (inliers in original photo px, footprint in tile px)."""
    assert h.h is not None and h.inlier_mask is not None and h.pts_work is not None and h.pts_tile is not None
    inv = np.linalg.inv(h.view.affine)
    photo_pts = project(inv, h.pts_work[h.inlier_mask])
    w0, h0 = h.view.original_size
    corners = np.array([[0, 0], [w0, 0], [w0, h0], [0, h0]], float)
    fp = project(h.h @ h.view.affine, corners)
    work_h, work_w = h.view.image.shape[:2]
    return MatchDetail(
        h.tile.id,
        photo_pts,
        h.pts_tile[h.inlier_mask],
        fp,
        h.nadir_tile_px or (float("nan"), float("nan")),
        h.view.rotation_deg,
        footprint_scale(h.h, work_w, work_h),
        h.nadir_sigma_px,
        h.h @ h.view.affine,
    )
