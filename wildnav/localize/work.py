"""What one photo's localization on one cache level computed, kept for a later localization of the same photo there.

A photo without a heading is localized twice on its level when the heading pre-search gives no fix: first with the
pre-search's best rotations, then with every rotation (:mod:`wildnav.localize.levels`). The second pass plans the
same views for those rotations, ranks the same tiles and verifies some of the same (view, tile) pairs; every one of
those steps is deterministic, so :class:`PhotoWork` hands it the first pass's results instead of computing them
again (the fixes are those of the two passes computed apart, tested).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from wildnav.localize.ranking import TileScore
from wildnav.localize.verification import Hypothesis
from wildnav.localize.views import View
from wildnav.mapformat import TileRecord

ViewKey = tuple[float, float, float, bool]


def view_key(view: View) -> ViewKey:
    """What makes a planned view of a photo what it is: its rotation and scales (the plan is deterministic)."""
    return (view.rotation_deg, view.scale, view.expected_scale, view.scale_known)


@dataclass
class PhotoWork:
    """Views with their features, tile rankings and verifications of one photo on one level (one metadata, one
    prior), by view; valid only for that photo, level, metadata and prior."""

    views: dict[ViewKey, View] = field(default_factory=dict)
    rankings: dict[tuple[ViewKey, tuple[str, ...]], list[TileScore]] = field(default_factory=dict)
    verified: dict[tuple[ViewKey, str, float, bool], Hypothesis] = field(default_factory=dict)

    def reuse_views(self, views: Sequence[View]) -> list[View]:
        """``views`` with each one planned before replaced by that earlier view (its features kept)."""
        return [self.views.setdefault(view_key(v), v) for v in views]

    def rank(self, rank: Callable[[Any, list[str]], list[TileScore]], view: View, candidates: list[str]
             ) -> list[TileScore]:  # fmt: skip
        """``rank(view.features, candidates)``, or its earlier result for this view and these candidates."""
        key = (view_key(view), tuple(candidates))
        if key not in self.rankings:
            self.rankings[key] = rank(view.features, candidates)
        return self.rankings[key]

    def verify(self, verify: Callable[..., Hypothesis], view: View, tile: TileRecord, score: float,
               nadir: tuple[float, float], *, exhaustive: bool = False, **kw: Any) -> Hypothesis:  # fmt: skip
        """``verify(view, tile, score, nadir, exhaustive=..., **kw)``, or its earlier result for this pair."""
        key = (view_key(view), tile.id, score, exhaustive)
        if key not in self.verified:
            self.verified[key] = verify(view, tile, score, nadir, exhaustive=exhaustive, **kw)
        return self.verified[key]
