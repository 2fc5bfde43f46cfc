"""Heading search for a photo without a heading, on a coarser pyramid level first.

Without a heading the localizer extracts one view per ``rotation_step_deg`` (8 at 45 deg) and verifies the
best (view, tile) pairs of all of them: extraction alone costs 8x a photo with a heading. ALIKED and DISK are
not rotation-invariant, but they are scale-consistent across the pyramid: the photo seen on the next coarser
level at that level's ground scale is a quarter of the pixels, and its ranking scores still tell the right
rotation from the wrong ones. :func:`rank_rotations` scores every rotation there; the photo is then localized
on its own level with the best ``HEADING_CANDIDATES`` rotations as its only views, their (view, tile) pairs
verified best first across them (one verification budget, as the full search has), and only when that gives no
fix does the full rotation search run (a miss costs the pre-search more).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from wildnav.localize.result import Prior
from wildnav.metadata import PhotoMetadata

#: Rotations of the pre-search tried as headings before the full search (best ranked first). See bench "real".
HEADING_CANDIDATES = 2

#: The pre-search's canvas budget (px; the localizer's own is ``max_work_pixels``, 160,000): ranking a rotation
#: needs fewer keypoints than fitting a homography. Measured on the 60 views without heading of bench "real"
#: (native, fine, degraded, low and nometa maps of four areas): the same status for every view at 160,000 and
#: 40,000 px (57 fixes; an error changed by 1.25 m at most, where another rotation won) and 16 % less CPU
#: (272 -> 227 s in all).
PRESEARCH_MAX_WORK_PIXELS = 40_000


def rank_rotations(coarse: Any, image: np.ndarray, meta: PhotoMetadata | None, prior: Prior | None = None,
                   ) -> list[tuple[float, float]]:  # fmt: skip
    """``(rotation_deg, best tile score)`` of every rotation of the search, seen on the ``coarse`` level's
    localizer within :data:`PRESEARCH_MAX_WORK_PIXELS`, best first (rotations without usable keypoints are left
    out)."""
    candidates = coarse.candidate_tiles(prior)
    if not candidates:
        return []
    views = coarse.views
    cap = views.config.max_work_pixels
    budget = min(cap, PRESEARCH_MAX_WORK_PIXELS) if cap else PRESEARCH_MAX_WORK_PIXELS
    planner = replace(views, config=replace(views.config, max_work_pixels=budget))
    out = []
    for view in planner.plan(image, meta):
        feats = coarse.extract_view(view)
        if len(feats) < 4:
            continue
        scores = coarse.ranker(feats, candidates)
        out.append((float(view.rotation_deg), max((s.score for s in scores), default=0.0)))
    return sorted(out, key=lambda rs: -rs[1])

