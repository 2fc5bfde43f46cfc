"""Heading search for a photo without a heading, on a coarser pyramid level first.

Without a heading the localizer extracts one view per ``rotation_step_deg`` (8 at 45 deg) and verifies the
best (view, tile) pairs of all of them: extraction alone costs 8x a photo with a heading. ALIKED and DISK are
not rotation-invariant, but they are scale-consistent across the pyramid: the photo seen on the next coarser
level at that level's ground scale is a quarter of the pixels, and its ranking scores still tell the right
rotation from the wrong ones. A photo on the coarsest level has no coarser one: its rotations are scored on its
own level, each view cut to its centre at the same scale (:func:`central_crop`; a smaller canvas of the same
photo would be a coarser scale than the level's features). :func:`rank_rotations` scores every rotation; the
photo is then localized on its own level with the best ``HEADING_CANDIDATES`` rotations as its only views, their
(view, tile) pairs verified best first across them (one verification budget, as the full search has), and only
when that gives no fix does the full rotation search run (a miss costs the pre-search more).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from wildnav.localize.result import Prior
from wildnav.localize.views import View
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
                   *, crop: bool = False) -> list[tuple[float, float]]:  # fmt: skip
    """``(rotation_deg, best tile score)`` of every rotation of the search, seen on the ``coarse`` level's
    localizer within :data:`PRESEARCH_MAX_WORK_PIXELS`, best first (rotations without usable keypoints are left
    out). With ``crop`` (a photo on the coarsest level: there is no coarser one) each view is that level's own,
    cut to its central :data:`PRESEARCH_MAX_WORK_PIXELS` (:func:`central_crop`) instead of scaled down to them."""
    candidates = coarse.candidate_tiles(prior)
    if not candidates:
        return []
    views = coarse.views
    cap = views.config.max_work_pixels
    budget = min(cap, PRESEARCH_MAX_WORK_PIXELS) if cap else PRESEARCH_MAX_WORK_PIXELS
    planner = views if crop else replace(views, config=replace(views.config, max_work_pixels=budget))
    out = []
    for view in planner.plan(image, meta):
        if crop:
            view = central_crop(view, budget)
        feats = coarse.extract_view(view)
        if len(feats) < 4:
            continue
        scores = coarse.ranker(feats, candidates)
        out.append((float(view.rotation_deg), max((s.score for s in scores), default=0.0)))
    return sorted(out, key=lambda rs: -rs[1])


def central_crop(view: View, max_pixels: int) -> View:
    """The centre of ``view``, at most ``max_pixels`` of it in its aspect (same rotation and scale: its features
    describe the same ground at the level's resolution, what a smaller canvas would not; without features)."""
    h, w = view.image.shape[:2]
    if h * w <= max_pixels:
        return replace(view, features=None)
    f = math.sqrt(max_pixels / (h * w))
    ch, cw = max(1, int(h * f)), max(1, int(w * f))
    y0, x0 = (h - ch) // 2, (w - cw) // 2
    shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    return replace(view, image=view.image[y0 : y0 + ch, x0 : x0 + cw], valid=view.valid[y0 : y0 + ch, x0 : x0 + cw],
                   affine=shift @ view.affine, features=None)  # fmt: skip
