"""The retry: a top-ranked tile that the windowed, capped match could not fix is matched once more with everything.

Two speed shortcuts of verification are tuned on same-season imagery: the coarse window (the tile keypoints near
the photo's mutual nearest neighbours) and the caps on the keypoints the full matcher sees (the strongest first).
Across seasons both can drop the matches that would fix the photo: the mutual neighbours collapse, and the
strongest keypoints of one season are not those the other shares. So a hypothesis among the first ``retry_top``
verified of a photo that ends with too few inliers (:data:`RETRY_REASONS`), but with at least
``retry_min_inliers``, on a match that the window or a cap restricted, is verified again with every keypoint of
the tile and the photo (``Verifier.verify(..., exhaustive=True)``): at most ``retry_max`` times per localization
(one :meth:`Localizer.localize` call: one cache level, one heading), and none once its retries took
``retry_budget_s``. The retried hypothesis passes every acceptance check and
the decision like any other; it replaces the first only when it is better (accepted, or more inliers). Measured
in bench/RESULTS.md ("change": retry without the coarse window and the cap).
"""

from __future__ import annotations

import time
from collections.abc import Callable

from wildnav.localize.config import VerificationConfig
from wildnav.localize.verification import Hypothesis

#: The rejection a retry may turn into a fix: too few inliers. A hypothesis that found enough inliers and failed a
#: geometric check would fail it again with more keypoints of the same place; one without any homography
#: (``degenerate_homography``: no inliers) is below every ``retry_min_inliers`` floor.
RETRY_REASONS = ("few_matches",)


class RetryBudget:
    """One localization's retries: whether a verified hypothesis gets one (:meth:`wants`), and running it
    (:meth:`run`)."""

    def __init__(self, config: VerificationConfig) -> None:
        self.config = config
        self.count = 0  # retries run so far
        self.spent_s = 0.0  # their wall time
        self.kept = 0  # retries whose hypothesis replaced the first
        #: per retry: the tile, the first match's inliers and reason, the retry's inliers and reason
        self.log: list[tuple[str, int, str | None, int, str | None]] = []

    def wants(self, hyp: Hypothesis, rank: int) -> bool:
        """Whether ``hyp``, the ``rank``-th verified of the photo (0: the first), is retried."""
        cfg = self.config
        return (
            rank < cfg.retry_top
            and hyp.restricted
            and hyp.reason in RETRY_REASONS
            and hyp.inliers >= cfg.retry_min_inliers
            and self.count < cfg.retry_max
            and self.spent_s < cfg.retry_budget_s
        )

    def run(self, first: Hypothesis, verify: Callable[[], Hypothesis]) -> Hypothesis:
        """The exhaustive verification ``verify()`` of ``first``'s (view, tile), timed and counted; the better of
        the two (:func:`better`)."""
        t = time.perf_counter()
        again = verify()
        self.spent_s += time.perf_counter() - t
        self.count += 1
        self.log.append((first.tile.id, first.inliers, first.reason, again.inliers, again.reason))
        if better(again, first):
            self.kept += 1
            return again
        return first


def better(a: Hypothesis, b: Hypothesis) -> bool:
    """Whether hypothesis ``a`` beats ``b`` of the same (view, tile): accepted first, then more inliers."""
    return (a.reason is None, a.inliers) > (b.reason is None, b.inliers)
