"""The localizer's options, one group per stage (docs "wildnav run" explains each).

``LocalizerConfig.from_kwargs(top_k=5, ransac_px=3)`` takes the flat option names (what ``--options``, the
benchmarks and ``single_localizer(**conf)`` pass) and routes each to its group; ``config.top_k`` reads one back.
Every name is unique across the groups.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

from wildnav.acceptance import AcceptanceConfig
from wildnav.errors import InvalidInputError
from wildnav.features.pyramid import GSD_FACTOR, MAX_WORK_PIXELS, MAX_WORK_SIDE


@dataclass(frozen=True)
class ViewConfig:
    """Views: how the photo is rotated and scaled before extraction (:mod:`wildnav.localize.views`)."""

    gsd_factor: float = GSD_FACTOR  # working photo GSD = tile-feature GSD x gsd_factor
    max_work_side: int = MAX_WORK_SIDE  # cap on the working photo's long side (px)
    max_work_pixels: int = MAX_WORK_PIXELS  # cap on the rotated working canvas (px, black corners included; 0: none)
    unknown_scale_fractions: tuple[float, ...] = (0.35, 0.7)  # working long side / tile long side
    rotation_step_deg: float = 45.0  # rotation search step when the heading is unknown
    border_px: int = 4  # drop keypoints this close to the rotated photo's border


@dataclass(frozen=True)
class RankingConfig:
    """Ranking: which tiles the full matcher sees (:mod:`wildnav.localize.ranking`)."""

    top_k: int = 3  # tiles passed to the full matcher (per photo; a rotation search adds one)
    rank_tile_keypoints: int = 512  # strongest cached descriptors per tile used for ranking
    rank_photo_keypoints: int = 1024
    rank_min_similarity: float | None = None  # mutual-NN similarity floor for ranking (None: per extractor)
    rank_low_similarity: float = 0.5  # weak mutual neighbours also count, x rank_low_weight (ranking.tile_scores)
    rank_low_weight: float = 0.3
    rank_fallback_ratio: float | None = 0.9  # when no tile passes the floors: Lowe-ratio mutual neighbours (None: off)


@dataclass(frozen=True)
class ShortlistConfig:
    """Shortlist: the tile index in front of the exact ranking, on large candidate sets (:mod:`wildnav.index`)."""

    index_shortlist: int = 10  # tiles the index passes to the exact ranking (at least top_k)
    index_exact_below: int = 64  # candidate sets up to this size (a prior disc, tracking) skip the index


@dataclass(frozen=True)
class VerificationConfig:
    """Verification: matcher and robust homography per (view, tile) (:mod:`wildnav.localize.verification`)."""

    window_min_similarity: float = 0.5  # mutual-NN floor of the coarse window
    coarse_window: bool = True  # full matcher only on the tile keypoints near the photo (ranking.coarse_windows)
    coarse_window_min_keypoints: int = 600  # ... for tiles with more cached keypoints than this
    match_tile_keypoints: int = 1024  # cap on the tile keypoints given to the full matcher (strongest first; 0: all)
    photo_window: bool = True  # ... and only the photo keypoints the coarse window maps onto the tile
    match_photo_keypoints: int = 0  # cap on the photo keypoints given to the full matcher (strongest first; 0: all)
    ransac_px: float = 4.0
    ransac_iterations: int = 2000
    refit_inliers: bool = True  # the homography refitted by least squares on MAGSAC's inliers (stable under noise)
    fast_verify: bool = True  # try a homography on the coarse window's mutual neighbours before the full matcher
    fast_min_inliers: int = 60  # ... accepted (no full matcher) only with this many inliers and every check passed
    # the retry (wildnav.localize.retry): a top-ranked tile whose windowed, capped match ends with too few inliers is
    # matched once more with every keypoint of the tile and the photo (no coarse window, no caps). Measured in
    # bench/RESULTS.md "change" (retry without the coarse window and the cap): on bench_change's 560 views
    # (ALIKED, SIFT) retrying the first 3 tiles up to 3 times gave 1 fix more (SIFT) than the first tile once, for
    # 35 retries against 9; no retry from 0-5 first inliers gave a fix, those it gave (real imagery, SIFT:
    # hyderabad-semiarid and the cross pair) came from 6-12
    retry_top: int = 1  # ... tiles among the first this many verified per localization (0: never)
    retry_min_inliers: int = 6  # ... whose first match kept at least this many inliers (4 fit any homography)
    retry_max: int = 1  # ... at most this many retries per localization (one cache level, one heading)
    retry_budget_s: float = 2.0  # ... and none starts once they took this long (s; binds with retry_max > 1)


@dataclass(frozen=True)
class PositionConfig:
    """Position: the ground point under the camera and its 1-sigma (:mod:`wildnav.localize.position`)."""

    pose_from_homography: bool = True  # ground point under the camera from the homography (needs the focal length)
    pose_max_tilt_deg: float = 20.0  # ... used only when the recovered tilt from nadir is at most this
    pose_height_ratio: tuple[float, float] = (0.6, 1.6)  # ... and its height / the recorded altitude lies in this
    pose_min_shift_deg: float = 0.5  # ... and it moves the nadir by more than height x tan(this) (else: recorded)
    pose_min_sigmas: float = 3.0  # ... and by more than this many of its own sigmas (half-sampled inliers)
    pose_bootstrap: int = 8  # half-samples for that sigma (0: no such test)
    # the half-sampled RMS is scaled by this: 8 half-samples estimate a sigma with 16 degrees of freedom (2-D), and
    # covering 2 sigma as a known sigma does (98 %) takes x1.14 for that alone (F(2, 16)). Fitted on bench_real's
    # ontario-rural and changhua-urban views (native, nometa, degraded, and ontario-rural low: 68 fixes) as the
    # smallest factor (steps of 0.05) whose largest error/sigma there is what 68 draws of a 2-D Gaussian give
    # (sqrt(ln 68) = 2.05): 1.25 (max 2.55 -> 2.04); checked on colorado-forest and hyderabad-semiarid, the demo
    # and the cross pair (bench/RESULTS.md "sigma")
    pose_sigma_factor: float = 1.25
    # photos that record no attitude (PhotoMetadata.attitude_recorded): the tilt is an uncertainty, not zero
    assumed_tilt_deg: float = 5.0  # 1-sigma tilt from nadir of such a camera (docs "wildnav run": why 5)
    pose_max_tilt_unknown_deg: float = 45.0  # pose_max_tilt_deg for them (an oblique photo is not implausible)
    self_calibrate: bool = True  # no focal length: estimate it from the homography (pose.focal_from_homography)
    # relative 1-sigma of the focal length the pose uses, recorded / self-calibrated: the pose's nadir moves by
    # about that share of its offset from the principal point's ground point (h x tan(tilt)); see bench "real"
    pose_focal_rel_sigma: tuple[float, float] = (0.05, 0.1)
    assumed_hfov_deg: float = 70.0  # horizontal field of view assumed to guess the height when nothing gives it


@dataclass(frozen=True)
class DecisionConfig:
    """Decision: when to stop verifying, and fix or no fix (:mod:`wildnav.localize.decision`)."""

    min_confidence: float = 0.5
    early_stop: bool = True  # stop verifying once the best-ranked hypotheses settle it (decision.skippable)
    early_stop_rank_ratio: float = 0.5  # skip a tile ranked below this x the accepted tile's score (see docs)
    early_stop_strong_inliers: int = 60  # ... an accepted tile with at least this many inliers (0: no such rule)
    early_stop_strong_rank_ratio: float = 0.75  # ... skips those ranked below this x its score (bench "runtime")
    early_stop_track_sigmas: float = 3.0  # ... skip all once a fix lies this many sigmas from the track's prediction
    early_stop_track_max_m: float = 25.0  # ... and at most this far from it (0: never stop on the track)
    base_places: bool = True  # a layer tile's fix: its original verifies it too and matches as well -> the original
    twin_after_failure: bool = True  # a refreshed map's tile that fails verification: its twin (another layer) next


#: The stage groups of :class:`LocalizerConfig`, by attribute name.
GROUPS: dict[str, type] = {
    "views": ViewConfig,
    "ranking": RankingConfig,
    "shortlist": ShortlistConfig,
    "verification": VerificationConfig,
    "position": PositionConfig,
    "decision": DecisionConfig,
    "acceptance": AcceptanceConfig,
}
_GROUP_OF: dict[str, str] = {f.name: g for g, cls in GROUPS.items() for f in fields(cls)}


@dataclass(frozen=True)
class LocalizerConfig:
    """Every option of the localizer, grouped by stage; flat names read through (``config.top_k``)."""

    views: ViewConfig = field(default_factory=ViewConfig)
    ranking: RankingConfig = field(default_factory=RankingConfig)
    shortlist: ShortlistConfig = field(default_factory=ShortlistConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    position: PositionConfig = field(default_factory=PositionConfig)
    decision: DecisionConfig = field(default_factory=DecisionConfig)
    acceptance: AcceptanceConfig = field(default_factory=AcceptanceConfig)
    warm_up: bool = True  # run the extractor and matcher once at construction (first calls are slow)

    @classmethod
    def from_kwargs(cls, **conf: Any) -> LocalizerConfig:
        """A configuration from flat option names (unknown names: one clear error)."""
        return cls().updated(**conf)

    def updated(self, **conf: Any) -> LocalizerConfig:
        """A copy with the flat options ``conf`` changed (groups may also be given whole, by group name)."""
        unknown = sorted(k for k in conf if k not in _GROUP_OF and k not in GROUPS and k != "warm_up")
        if unknown:
            raise InvalidInputError(f"unknown localizer option(s): {unknown}")
        changes: dict[str, Any] = {k: conf[k] for k in conf if k in GROUPS or k == "warm_up"}
        for group in GROUPS:
            values = {k: v for k, v in conf.items() if _GROUP_OF.get(k) == group}
            if values:
                changes[group] = replace(changes.get(group, getattr(self, group)), **values)
        return replace(self, **changes)

    def flat(self) -> dict[str, Any]:
        """Every option by its flat name (what :meth:`from_kwargs` takes)."""
        out: dict[str, Any] = {f.name: getattr(getattr(self, g), f.name) for g, c in GROUPS.items() for f in fields(c)}
        out["warm_up"] = self.warm_up
        return out

    def __getattr__(self, name: str) -> Any:
        group = _GROUP_OF.get(name)
        if group is None:
            raise AttributeError(f"{type(self).__name__} has no option {name!r}")
        return getattr(getattr(self, group), name)
