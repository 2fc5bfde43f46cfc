"""The localizer: one photo in, a fix or an honest no_fix out, through the stages of this package.

Per photo (:meth:`Localizer.localize`): views (:mod:`~wildnav.localize.views`), features of each view extracted
once with the map's extractor, candidate tiles (the map answers which meet the prior disc) ranked from the
cached descriptors (:mod:`~wildnav.localize.ranking`), the best few verified
(:mod:`~wildnav.localize.verification`, :mod:`~wildnav.localize.position`; a top-ranked tile with too few inliers
retried with all its keypoints: :mod:`~wildnav.localize.retry`), and the decision
(:mod:`~wildnav.localize.decision`).
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wildnav.accuracy import result_sigma_m
from wildnav.camera import nadir_pixel
from wildnav.errors import ImageReadError, InvalidInputError, MapFormatError
from wildnav.features.base import Features
from wildnav.features.extractor import MIN_IMAGE_PX
from wildnav.geo import GEOD
from wildnav.index import TileIndex
from wildnav.localize.base import PhotoLocalizer
from wildnav.localize.config import LocalizerConfig
from wildnav.localize.decision import Skipped, decide, skippable
from wildnav.localize.position import PositionEstimator
from wildnav.localize.ranking import TileRanker, TileScore, min_similarity_for
from wildnav.localize.result import LocalizationResult, Prior, unreadable_result
from wildnav.localize.retry import RetryBudget
from wildnav.localize.verification import Hypothesis, Verifier
from wildnav.localize.views import View, ViewPlanner, camera_for, extract_view, feature_gsd_m
from wildnav.localize.views import ground_gsd_m as photo_ground_gsd_m
from wildnav.localize.work import PhotoWork
from wildnav.mapformat import LAYER_SEP, MapFolder, MapManifest, TileRecord, split_layered_id
from wildnav.metadata import PhotoMetadata
from wildnav.photos import load_photo

log = logging.getLogger(__name__)


class Localizer(PhotoLocalizer):
    """Localize photos against one cache level of a map with one extractor (built by
    :mod:`wildnav.localize.factory`, which loads the map, the extractor and the caches)."""

    def __init__(
        self,
        folder: MapFolder,
        manifest: MapManifest,
        extractor: Any,
        tile_features: Mapping[str, Features],
        config: LocalizerConfig | None = None,
        *,
        index: TileIndex | None = None,
        photo_extractor: Any = None,
    ) -> None:
        """``tile_features``: the level's cached features by tile id (possibly lazy). ``index``: the map's tile index
        of this level, put in front of the exact ranking (:class:`TileRanker`). ``photo_extractor`` (default:
        ``extractor``) describes the photos: the base configuration of a pyramid level, whose smaller ``max_side``
        must not shrink the pre-scaled working photo."""
        if not manifest.tiles:
            raise MapFormatError(f"map {folder.root} has no tiles")
        self.folder, self.manifest = folder, manifest
        self.extractor = extractor
        self.matcher = self.extractor.matcher()
        self.photo_extractor = photo_extractor or self.extractor
        self.tile_features = tile_features
        self.tile_index = index
        self.tiles: dict[str, TileRecord] = {t.id: t for t in manifest.tiles if t.id in tile_features}
        conf_of = getattr(self.extractor, "conf", {})
        self.rotation_invariant = bool(conf_of.get("rotation_invariant", False)) or str(
            self.extractor.name
        ).startswith("sift")
        self.matcher_type = str(conf_of.get("matcher", {}).get("type", "lightglue"))
        self.load_time_s = 0.0  # set by the factory: the caches' load
        #: per refreshed layer, per tile: the largest sigma_m of the fixes its imagery came from (added to a fix's)
        self.layer_sigmas = {str(d.get("name")): {t: float(q.get("max_sigma_m") or 0.0)
                                                  for t, q in dict(d.get("quality", {})).items()}
                             for d in manifest.layers}  # fmt: skip
        self.config = config or LocalizerConfig()  # builds the stages

    @property
    def config(self) -> LocalizerConfig:
        """The options; setting them rebuilds the stages (the exhaustive ranker's index only when its options
        change)."""
        return self._config

    @config.setter
    def config(self, config: LocalizerConfig) -> None:
        self._config = config
        self.rank_min_similarity = min_similarity_for(self.extractor, config.ranking)
        old = getattr(self, "ranker", None)
        #: ranks candidate tiles for a photo's features (exact scores; the tile index shortlists on large sets)
        self.ranker = TileRanker(self.tile_features, list(self.tiles), config.ranking, self.rank_min_similarity,
                                 index=self.tile_index, shortlist=config.shortlist)  # fmt: skip
        if old is not None and old.config.rank_tile_keypoints == config.ranking.rank_tile_keypoints:
            self.ranker.reuse_descriptors(old)
        self.views = ViewPlanner(
            config.views, feature_gsd_m(self.manifest, self.extractor), self.manifest.gsd_m,
            max(self.manifest.tile_width, self.manifest.tile_height), self.rotation_invariant,
        )  # fmt: skip
        self.verifier = Verifier(
            self.tile_features, self.matcher, config.verification, config.acceptance,
            PositionEstimator(config.position, self.manifest.gsd_m),
            rank_photo_keypoints=config.ranking.rank_photo_keypoints,
        )  # fmt: skip

    def warm_up(self) -> None:
        """Run the extractor and the matcher once on a small textured image: the first calls of a torch model
        allocate and pick kernels (seconds), which must not land on the first photo of a flight."""
        rng = np.random.default_rng(0)
        img = cv2.GaussianBlur(rng.integers(0, 256, (256, 256, 3), dtype=np.uint8), (3, 3), 0)
        try:
            f = self.photo_extractor.extract(img)
            if len(f) >= 4:
                self.matcher.match(f, f)
        except Exception as exc:  # warm-up is an optimisation only; a real problem shows on the first photo
            log.debug("warm-up failed: %s", exc)

    # -- the stages, as the localizer runs them ---------------------------------------------------------------
    @property
    def feature_gsd_m(self) -> float:
        """Ground size of one pixel of the image the tile features were detected in (metres)."""
        return self.views.feature_gsd_m

    @property
    def decode_long_side(self) -> int:
        """The smallest long side a photo may be decoded at (:attr:`ViewPlanner.decode_long_side`)."""
        return self.views.decode_long_side

    def candidate_tiles(self, prior: Prior | None = None) -> list[str]:
        """All tile ids, or those whose footprint meets the prior disc (the map answers)."""
        if prior is None:
            return list(self.tiles)
        return [t for t in self.manifest.tiles_meeting_disc(prior.latitude, prior.longitude, prior.radius_m)
                if t in self.tiles]  # fmt: skip

    def plan_views(self, image: np.ndarray, meta: PhotoMetadata | None, rotations: Sequence[float] | None = None
                   ) -> list[View]:  # fmt: skip
        """The rotated, scaled versions of ``image`` to extract features from (:meth:`ViewPlanner.plan`)."""
        return self.views.plan(image, meta, rotations)

    def ground_gsd_m(self, w0: int, h0: int, meta: PhotoMetadata | None) -> float | None:
        """Mean ground metres per pixel of a ``w0`` x ``h0`` photo, or None (:func:`views.ground_gsd_m`)."""
        return photo_ground_gsd_m(meta, w0, h0)

    def extract_view(self, view: View) -> Features:
        """Features of a view; keypoints near the rotated photo's border are dropped."""
        return extract_view(self.photo_extractor, view, self.config.views.border_px)

    # -- one photo -------------------------------------------------------------------------------------------
    def localize(
        self,
        image_or_path: np.ndarray | str | Path,
        metadata: PhotoMetadata | None = None,
        prior: Prior | None = None,
        *,
        filename: str | None = None,
        rotations: Sequence[float] | None = None,
        work: PhotoWork | None = None,
    ) -> LocalizationResult:
        """Localize one photo (an RGB array or a file). Never raises for a bad photo: returns a ``no_fix``.
        Without a heading, ``rotations`` (clockwise degrees) are searched instead of every ``rotation_step_deg``;
        ``work`` keeps what this photo's localizations on this level computed, for the next one (same metadata and
        prior: :class:`~wildnav.localize.work.PhotoWork`)."""
        t0 = time.perf_counter()
        name = filename or (Path(image_or_path).name if isinstance(image_or_path, (str, Path)) else "photo")
        try:
            if isinstance(image_or_path, (str, Path)):
                image, file_meta = load_photo(image_or_path, min_long_side=self.decode_long_side)
                metadata = metadata or file_meta
            else:
                image = np.asarray(image_or_path)
                if image.ndim == 2:
                    image = np.repeat(image[..., None], 3, axis=2)
                if image.ndim != 3 or image.shape[2] < 3 or image.dtype != np.uint8:
                    raise ImageReadError(f"expected an HxWx3 uint8 RGB image, got {image.shape} {image.dtype}")
                image = np.ascontiguousarray(image[..., :3])
        except ImageReadError as exc:
            return unreadable_result(name, exc, time.perf_counter() - t0)
        result = self._localize_image(image, metadata, prior, name, rotations, work)
        if metadata is not None and metadata.width and image.shape[1] != metadata.width:  # decoded at reduced size
            _to_photo_pixels(result, metadata.width / image.shape[1])
        result.time_s = time.perf_counter() - t0
        return result

    def _localize_image(
        self, image: np.ndarray, meta: PhotoMetadata | None, prior: Prior | None, name: str,
        rotations: Sequence[float] | None = None, work: PhotoWork | None = None,
    ) -> LocalizationResult:  # fmt: skip
        cfg = self.config
        candidates = self.candidate_tiles(prior)
        if not candidates:
            return LocalizationResult(name, "no_fix:outside_map", message="the prior region does not meet the map")
        h0, w0 = image.shape[:2]
        cam = camera_for(meta, w0, h0)
        if cam is not None and meta is not None:
            try:
                nadir = nadir_pixel(cam, meta.camera_pitch_deg, meta.camera_roll_deg)
            except InvalidInputError as exc:
                return LocalizationResult(name, "no_fix:nadir_not_in_view", message=str(exc))
        else:
            nadir = (w0 / 2.0, h0 / 2.0)
        attitude_known = meta is not None and meta.attitude_recorded
        stages = {"views": 0.0, "extract": 0.0, "rank": 0.0, "verify": 0.0}  # wall s per stage
        t = time.perf_counter()
        views = self.plan_views(image, meta, rotations)
        if work is not None:
            views = work.reuse_views(views)
        stages["views"] = time.perf_counter() - t
        ranked: list[tuple[View, TileScore]] = []
        small = [v for v in views if min(v.image.shape[:2]) < MIN_IMAGE_PX]
        if small and len(small) == len(views):  # the ground it covers is a few map pixels (a photo near the ground)
            h, w = small[0].image.shape[:2]
            return LocalizationResult(name, "no_fix:too_small", message=f"the photo covers {w}x{h} px of the map at "
                                      "its resolution: too little ground to match")  # fmt: skip
        for view in views:
            if min(view.image.shape[:2]) < MIN_IMAGE_PX:
                continue
            t = time.perf_counter()
            feats = view.features if view.features is not None else self.extract_view(view)
            stages["extract"] += time.perf_counter() - t
            if len(feats) < 4:
                continue
            t = time.perf_counter()
            scores = self.ranker(feats, candidates) if work is None else work.rank(self.ranker, view, candidates)
            ranked.extend((view, s) for s in scores)
            stages["rank"] += time.perf_counter() - t
        if not ranked:
            return LocalizationResult(name, "no_fix:few_features", message="no usable keypoints in the photo")
        ranked.sort(key=lambda vs: -vs[1].score)
        budget = cfg.ranking.top_k if len(views) == 1 else cfg.ranking.top_k + 1
        picked = [vs for vs in _best_layer(ranked) if vs[1].score > 0][:budget]
        if self.layer_sigmas and cfg.decision.twin_after_failure:
            picked += _base_kept(ranked, picked, budget)
        if not picked:
            return LocalizationResult(name, "no_fix:few_matches", message="no tile shares descriptors with the photo")
        hyps: list[Hypothesis] = []
        skipped: list[Skipped] = []
        t = time.perf_counter()
        handoffs, twins = LAYER_HANDOFFS, (LAYER_TWINS if self.layer_sigmas else 0)
        retries = RetryBudget(cfg.verification)
        kw = {"camera": cam, "altitude_m": meta.altitude_m if meta else None, "attitude_known": attitude_known}
        verify = self.verifier.verify if work is None else functools.partial(work.verify, self.verifier.verify)
        i = -1
        while i + 1 < len(picked):
            i += 1
            v, s = picked[i]
            hyp = verify(v, self.tiles[s.tile], s.score, nadir, **kw)
            if retries.wants(hyp, i):
                again = functools.partial(verify, v, self.tiles[s.tile], s.score, nadir, **kw, exhaustive=True)
                hyp = retries.run(hyp, again)
            hyps.append(hyp)
            if handoffs and _handoff(hyps[-1], ranked, picked, i, self.tiles):
                handoffs -= 1
            elif twins and cfg.decision.twin_after_failure and _twin_next(hyps[-1], ranked, picked, i):
                twins -= 1
            if not cfg.decision.early_stop:
                continue
            rest = skippable(hyps, [score for _, score in picked[i + 1 :]], self.tiles, cfg.decision, prior)
            if rest is not None:
                skipped = rest
                break
        pair = self._base_twin(hyps, nadir, kw) if cfg.decision.base_places and self.layer_sigmas else None
        stages["verify"] = time.perf_counter() - t
        result = decide(name, hyps, cfg.decision, cfg.acceptance, self.matcher_type, skipped)
        if pair is not None and result.is_fix and result.tile == pair[0].tile.id:
            # the layer found the photo and its original tile verified it too: where the original matches as well
            # (its sigma <= the layer fix's sigma of the match alone), its exact registration places the photo; a
            # layer carries the placement error of the flight it was made from. Against the layer's full sigma,
            # the original's sigma won under a low sun too, where it covers its error badly (RESULTS "refresh")
            base = decide(name, [h for h in hyps if h is not pair[0]], cfg.decision, cfg.acceptance,
                          self.matcher_type, skipped)  # fmt: skip
            if base.is_fix and base.tile == pair[1].tile.id and self._sigma(base) <= self._sigma(result, False):
                result = base
        if pair is not None and result.tile == pair[1].tile.id:  # the original placed what the layer found
            result.extra["found_on_layer"] = split_layered_id(pair[0].tile.id)[1]
        result.extra["verified_tiles"] = len(hyps)
        result.extra["full_matcher_tiles"] = sum(h.method in ("full", "retry") for h in hyps)
        result.extra["retried_tiles"], result.extra["retry_s"] = retries.count, round(retries.spent_s, 4)
        if retries.log:
            result.extra["retries"] = retries.log
        result.extra["stage_s"] = stages
        if result.tile is not None:  # a refreshed layer's tile: the result names the grid tile and the layer apart
            result.tile, result.extra["layer"] = split_layered_id(result.tile)
            if result.detail is not None and result.extra["layer"] in self.layer_sigmas:
                result.detail.layer_sigma_m = self.layer_sigmas[result.extra["layer"]].get(result.tile, 0.0)
        return result

    def _base_twin(self, hyps: list[Hypothesis], nadir: tuple[float, float], kw: dict[str, Any]
                   ) -> tuple[Hypothesis, Hypothesis] | None:
        """When the best accepted hypothesis is a refreshed layer tile's: it and its original tile's hypothesis in
        the same view (verified now unless it was already, and appended to ``hyps``), if that is accepted too and
        agrees with it; else None."""
        accepted = [h for h in hyps if h.reason is None]
        if not accepted:
            return None
        best = max(accepted, key=lambda h: (h.inliers, h.rank_score))
        grid = split_layered_id(best.tile.id)[0]
        if grid == best.tile.id or grid not in self.tiles or best.lonlat is None:
            return None
        twin = next((h for h in hyps if h.tile.id == grid and h.view is best.view), None)
        if twin is None:
            twin = self.verifier.verify(best.view, self.tiles[grid], best.rank_score, nadir, **kw)
            hyps.append(twin)
        if twin.reason is not None or twin.lonlat is None:
            return None
        if GEOD.inv(best.lonlat[0], best.lonlat[1], twin.lonlat[0], twin.lonlat[1])[2] > self.config.acceptance.agree_m:
            return None  # both stay: decide() weighs the disagreement
        return best, twin

    def _sigma(self, result: LocalizationResult, placement: bool = True) -> float:
        """The fix's 1-sigma (:func:`wildnav.accuracy.result_sigma_m`); with ``placement``, a layer's placement
        included, else its match alone; inf without one."""
        if result.detail is not None and result.tile is not None:
            grid, layer = split_layered_id(result.tile)
            result.detail.layer_sigma_m = self.layer_sigmas.get(layer, {}).get(grid, 0.0) if placement else 0.0
        sigma = result_sigma_m(result, self.manifest.gsd_m) if result.is_fix else None
        return math.inf if sigma is None else sigma


#: A layer tile's hypothesis whose nadir falls outside it (``outside_tile``) hands the photo on to the tile that holds
#: it, this many times per photo: a refreshed layer covers only what the last flight saw, so the photo's best-sharing
#: layer tile is often not the one under the camera (bench/RESULTS.md "refresh").
LAYER_HANDOFFS = 2


def _handoff(hyp: Hypothesis, ranked: list[tuple[View, TileScore]], picked: list[tuple[View, TileScore]], i: int,
             tiles: Mapping[str, TileRecord]) -> bool:
    """After a layer tile's ``outside_tile`` hypothesis, put the best-ranked candidate (same view) whose footprint
    holds its ground point next in ``picked``, unless its grid tile is picked already; whether one was put."""
    if hyp.reason != "outside_tile" or hyp.lonlat is None or LAYER_SEP not in hyp.tile.id:
        return False
    view = picked[i][0]
    taken = {(id(v), split_layered_id(s.tile)[0]) for v, s in picked}
    for v, s in ranked:
        if v is view and (id(v), split_layered_id(s.tile)[0]) not in taken and tiles[s.tile].contains(*hyp.lonlat):
            picked.insert(i + 1, (v, s))
            return True
    return False


#: A refreshed map's candidate that fails verification hands its place to its best-ranked twin (the same grid tile
#: on another layer, or the original), this many times per photo: ranking keeps one of the twins (:func:`_best_layer`),
#: and the one that shares more descriptors is not always the one that verifies (bench/RESULTS.md "refresh").
LAYER_TWINS = 2


def _twin_next(hyp: Hypothesis, ranked: list[tuple[View, TileScore]], picked: list[tuple[View, TileScore]],
               i: int) -> bool:
    """After a refused hypothesis, put the best-ranked twin of its tile (same view, same grid tile, not picked yet)
    next in ``picked``; whether one was put."""
    if hyp.reason is None:
        return False
    view, grid = picked[i][0], split_layered_id(hyp.tile.id)[0]
    taken = {s.tile for v, s in picked if v is view}
    for v, s in ranked:
        if v is view and s.tile not in taken and s.score > 0 and split_layered_id(s.tile)[0] == grid:
            picked.insert(i + 1, (v, s))
            return True
    return False


def _base_kept(ranked: list[tuple[View, TileScore]], picked: list[tuple[View, TileScore]], budget: int
               ) -> list[tuple[View, TileScore]]:
    """The original tiles the map without its layers would verify (its best ``budget``) that ``picked`` lacks
    (neither they nor a twin of theirs): a layer tile can share more descriptors with a photo of its season than
    the right original tile does, and must not push that one out (bench/RESULTS.md "refresh")."""
    have = {(id(v), split_layered_id(s.tile)[0]) for v, s in picked}
    base = [(v, s) for v, s in ranked if LAYER_SEP not in s.tile and s.score > 0][:budget]
    return [(v, s) for v, s in base if (id(v), s.tile) not in have]


def _best_layer(ranked: list[tuple[View, TileScore]]) -> list[tuple[View, TileScore]]:
    """``ranked`` (best first) with one candidate per view and grid tile: of a tile and its refreshed layers' twins,
    the best-ranked only (the others show the same ground: they would take the places of other tiles)."""
    seen: set[tuple[int, str]] = set()
    out = []
    for v, s in ranked:
        key = (id(v), split_layered_id(s.tile)[0])
        if key not in seen:
            seen.add(key)
            out.append((v, s))
    return out


def _to_photo_pixels(result: LocalizationResult, factor: float) -> None:
    """Express a result's photo-side points in full-size photo pixels (the photo was decoded ``1/factor``)."""
    if result.detail is not None:
        result.detail.photo_points = result.detail.photo_points * factor
        if result.detail.photo_to_tile is not None:
            result.detail.photo_to_tile = result.detail.photo_to_tile @ np.diag([1.0 / factor, 1.0 / factor, 1.0])
