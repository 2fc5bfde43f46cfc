"""Localize one drone photo against a map folder's cached tile features.

Per photo (:meth:`Localizer.localize`), one module per stage, each with its own config group
(:class:`LocalizerConfig`: ``views``, ``ranking``, ``verification``, ``position``, ``decision``, ``acceptance``):

1. :mod:`~wildnav.localize.views`: the photo is rotated north-up with its heading (or, without a heading, at
   every ``rotation_step_deg``) and scaled so that one working pixel covers one tile-feature pixel on the
   ground (from the altitude and focal length; else a few scales as fractions of the tile size). Features of
   each view are extracted ONCE with the map's extractor.
2. :mod:`~wildnav.localize.ranking`: candidate tiles (all, or those whose footprint the map says meets the
   ``prior`` disc) are ranked from the cached descriptors; the full matcher runs on the best few only.
3. :mod:`~wildnav.localize.verification`: matcher and robust homography (``cv2.USAC_MAGSAC``) per pair, the
   acceptance checks of :mod:`wildnav.acceptance`; :mod:`~wildnav.localize.position` places the ground point
   under the camera (recorded attitude or the homography's pose) with its 1-sigma; the tile turns it into
   latitude/longitude (:meth:`wildnav.mapformat.TileRecord.pixel_to_lonlat`).
4. :mod:`~wildnav.localize.decision`: early stop, the best accepted hypothesis against the best disagreeing
   one, and a calibrated confidence (:mod:`wildnav.confidence`); below ``min_confidence`` the status is
   ``no_fix:low_confidence`` and the best guess is kept in the result.
"""

import os

# OpenMP threads that sleep instead of spinning while they wait: on a shared or loaded CPU, spinning made every
# torch call (ALIKED, LightGlue) take 2-3x the CPU time and wall time (bench/RESULTS.md "localize"). Only
# effective when set before torch is first imported (so before any stage module); an explicit OMP_WAIT_POLICY
# in the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from wildnav.localize.base import PhotoLocalizer, localize_file
from wildnav.localize.config import (
    DecisionConfig,
    LocalizerConfig,
    PositionConfig,
    RankingConfig,
    ShortlistConfig,
    VerificationConfig,
    ViewConfig,
)
from wildnav.localize.factory import build_localizer, load_extractor, single_localizer
from wildnav.localize.fallback import FallbackLocalizer
from wildnav.localize.levels import LevelledLocalizer
from wildnav.localize.localizer import Localizer
from wildnav.localize.ranking import DEFAULT_RANK_MIN_SIMILARITY, RANK_MIN_SIMILARITY, TileRanker
from wildnav.localize.result import FIX, LocalizationResult, MatchDetail, Prior
from wildnav.localize.verification import Hypothesis
from wildnav.localize.views import View, canvas_scale_cap, make_view

__all__ = [
    "DEFAULT_RANK_MIN_SIMILARITY",
    "FIX",
    "RANK_MIN_SIMILARITY",
    "DecisionConfig",
    "FallbackLocalizer",
    "Hypothesis",
    "LevelledLocalizer",
    "LocalizationResult",
    "Localizer",
    "LocalizerConfig",
    "MatchDetail",
    "PhotoLocalizer",
    "PositionConfig",
    "Prior",
    "RankingConfig",
    "ShortlistConfig",
    "TileRanker",
    "VerificationConfig",
    "View",
    "ViewConfig",
    "build_localizer",
    "canvas_scale_cap",
    "load_extractor",
    "localize_file",
    "make_view",
    "single_localizer",
]
