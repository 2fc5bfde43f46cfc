"""Ranking: cheap candidate-tile scores from cached descriptors (no tile is ever re-processed).

:func:`rank_tiles` scores every candidate tile by the number of mutual nearest neighbours between the
photo's descriptors and the tile's strongest cached descriptors, in one batched matrix product (chunked
over tiles to bound memory). It takes the candidate tile ids explicitly, so a prior region or a global
index can narrow the candidate set without touching the localization loop. :class:`TileRanker` is the stage the
localizer calls: the exact scores of :func:`tile_scores` (driven by :class:`RankingConfig`), with the map's tile
index (:class:`wildnav.index.TileIndex`) as a shortlist in front of them on large candidate sets
(:class:`~wildnav.localize.config.ShortlistConfig`).
"""

from __future__ import annotations

import sys
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from wildnav.features.base import Features
from wildnav.index import TileIndex
from wildnav.localize.config import RankingConfig, ShortlistConfig

#: Lowe ratio of the fallback ranking (:func:`tile_scores`), and the weight of its counts (below any count that
#: passes the similarity floors). See bench/RESULTS.md "real".
FALLBACK_RATIO = 0.9
FALLBACK_WEIGHT = 0.01

# Ranking similarity floor per extractor model (``rank_min_similarity=None``). Measured on the 40-tile bench
# map (bench/RESULTS.md "localize"): with ALIKED at 0.5 unrelated tiles score ~70 % of the true tile (chance
# mutual neighbours) and the true tile came 3rd; at 0.7 the true tile is first on every photo and unrelated
# tiles score ~0-15 %, which is what lets the early stop skip LightGlue on them. On real imagery a photo whose
# descriptors all fall below it is still ranked: the weak term and the Lowe-ratio fallback (tile_scores).
RANK_MIN_SIMILARITY = {"aliked": 0.7}
DEFAULT_RANK_MIN_SIMILARITY = 0.5


def min_similarity_for(extractor: Any, config: RankingConfig) -> float:
    """The ranking floor: ``config.rank_min_similarity``, else the extractor model's (RANK_MIN_SIMILARITY)."""
    if config.rank_min_similarity is not None:
        return config.rank_min_similarity
    model = str(getattr(extractor, "conf", {}).get("model", getattr(extractor, "name", "")))
    return RANK_MIN_SIMILARITY.get(model, DEFAULT_RANK_MIN_SIMILARITY)


@dataclass(frozen=True)
class TileScore:
    """A candidate tile and its ranking score (mutual-nearest-neighbour count)."""

    tile: str
    score: float


class DescriptorIndex:
    """The strongest ``max_keypoints`` descriptors of every tile, stacked as one (T, K, D) float32 array."""

    def __init__(self, tile_features: Mapping[str, Features], max_keypoints: int = 1024) -> None:
        self.tile_ids: list[str] = list(tile_features)
        self.position = {tid: i for i, tid in enumerate(self.tile_ids)}
        dims = {f.descriptors.shape[1] for f in tile_features.values() if f.descriptors.ndim == 2}
        self.dim = dims.pop() if len(dims) == 1 else (max(dims) if dims else 1)
        k = min(max_keypoints, max((len(f) for f in tile_features.values()), default=1)) or 1
        self.stack = np.zeros((len(self.tile_ids), k, self.dim), np.float32)
        self.counts = np.zeros(len(self.tile_ids), np.int64)
        for i, tid in enumerate(self.tile_ids):
            f = tile_features[tid]
            if len(f) == 0:
                continue
            order = f.strongest(k)
            d = np.asarray(f.descriptors[order], np.float32)
            self.stack[i, : len(order)] = d
            self.counts[i] = len(order)

    def __len__(self) -> int:
        return len(self.tile_ids)


def mutual_nn_counts(
    photo_descriptors: np.ndarray,
    stack: np.ndarray,
    min_similarity: float = 0.5,
    chunk_elements: int = 4_000_000,
) -> np.ndarray:
    """Mutual-nearest-neighbour counts between (N, D) photo descriptors and each tile of a (T, K, D) stack."""
    return mutual_nn_counts_at(photo_descriptors, stack, (min_similarity,), chunk_elements)[0]


def mutual_nn_counts_at(
    photo_descriptors: np.ndarray,
    stack: np.ndarray,
    thresholds: Sequence[float],
    chunk_elements: int = 4_000_000,
    *,
    ratio: float | None = None,
) -> np.ndarray:
    """(len(thresholds), T) mutual-NN counts, a neighbour counting where its similarity exceeds each threshold.

    With ``ratio``, a neighbour also has to pass Lowe's ratio test inside its tile: descriptor distance to the
    nearest tile descriptor < ``ratio`` x the distance to the second nearest (a test relative to the photo's
    own descriptor statistics, not an absolute similarity level).

    One matrix product per chunk of tiles (torch: multi-threaded GEMM and reductions along contiguous axes;
    the numpy version of the same reductions took ~0.7 CPU s for 40 tiles x 1024 descriptors). Chunks of
    ~4M similarities (16 MB) keep the reduction over photo keypoints in cache: 0.09 s instead of 0.18 s for
    700 photo x 40 tiles x 512 descriptors in one 57 MB block (bench/RESULTS.md "localize"). In a process without
    torch (the ONNX runtime: :mod:`wildnav.features.runtime`) the same counts come from numpy
    (:func:`mutual_nn_counts_numpy`).
    """
    if "torch" not in sys.modules:
        return mutual_nn_counts_numpy(photo_descriptors, stack, thresholds, chunk_elements, ratio=ratio)
    import torch

    n_tiles, k, dim = stack.shape
    out = np.zeros((len(thresholds), n_tiles), np.int64)
    if photo_descriptors.shape[0] == 0 or n_tiles == 0:
        return out
    p = torch.from_numpy(np.ascontiguousarray(photo_descriptors, np.float32))
    s = torch.from_numpy(np.ascontiguousarray(stack, np.float32))
    n = p.shape[0]
    step = max(1, chunk_elements // max(1, n * k))
    rows = torch.arange(n)[:, None]
    with torch.inference_mode():
        for start in range(0, n_tiles, step):
            block = s[start : start + step]
            c = block.shape[0]
            sim = (p @ block.reshape(c * k, dim).T).view(n, c, k)
            if ratio is None:
                best, nn_photo = sim.max(dim=2)  # (N, c): best tile keypoint for each photo keypoint
            else:
                top2, idx2 = sim.topk(min(2, k), dim=2)
                best, nn_photo = top2[..., 0], idx2[..., 0]
            nn_tile = sim.argmax(dim=0)  # (c, K): best photo keypoint for each tile keypoint
            back = torch.gather(nn_tile.T, 0, nn_photo)  # (N, c): nn_tile[t, nn_photo[i, t]]
            mutual = back == rows
            if ratio is not None and k >= 2:  # unit descriptors: distance^2 = 2 - 2 similarity
                d1 = (2.0 - 2.0 * top2[..., 0]).clamp_min(0.0)
                d2 = (2.0 - 2.0 * top2[..., 1]).clamp_min(0.0)
                mutual &= d1 < (ratio * ratio) * d2
            for j, th in enumerate(thresholds):
                out[j, start : start + c] = (mutual & (best > th)).sum(dim=0).numpy()
    return out


def mutual_nn_counts_numpy(
    photo_descriptors: np.ndarray,
    stack: np.ndarray,
    thresholds: Sequence[float],
    chunk_elements: int = 4_000_000,
    *,
    ratio: float | None = None,
) -> np.ndarray:
    """:func:`mutual_nn_counts_at` in numpy (no torch): the same counts, from one matrix product per chunk. A photo
    keypoint's best tile keypoint is mutual where the photo keypoint is that tile keypoint's best too, i.e. where its
    similarity equals the tile keypoint's column maximum (a reduction across rows, which numpy vectorises, where an
    argmax down the columns would copy the block); an exact tie of two photo keypoints counts both."""
    n_tiles, k, dim = stack.shape
    out = np.zeros((len(thresholds), n_tiles), np.int64)
    if photo_descriptors.shape[0] == 0 or n_tiles == 0:
        return out
    p = np.ascontiguousarray(photo_descriptors, np.float32)
    s = np.ascontiguousarray(stack, np.float32)
    n = p.shape[0]
    step = max(1, chunk_elements // max(1, n * k))
    for start in range(0, n_tiles, step):
        block = s[start : start + step]
        c = block.shape[0]
        cols = np.arange(c)[None, :]
        sim = (p @ block.reshape(c * k, dim).T).reshape(n, c, k)
        nn_photo = sim.argmax(axis=2)  # (N, c): best tile keypoint for each photo keypoint
        best = np.take_along_axis(sim, nn_photo[..., None], axis=2)[..., 0]
        col_max = sim.max(axis=0)  # (c, K): each tile keypoint's best similarity to the photo
        mutual = best >= col_max[cols, nn_photo]  # (N, c)
        if ratio is not None and k >= 2:  # unit descriptors: distance^2 = 2 - 2 similarity
            second = np.partition(sim, k - 2, axis=2)[..., k - 2]
            d1 = np.maximum(np.float32(2) - np.float32(2) * best, np.float32(0))
            d2 = np.maximum(np.float32(2) - np.float32(2) * second, np.float32(0))
            mutual &= d1 < np.float32(ratio * ratio) * d2
        for j, th in enumerate(thresholds):
            out[j, start : start + c] = (mutual & (best > th)).sum(axis=0)
    return out


def tile_scores(
    photo_descriptors: np.ndarray,
    stack: np.ndarray,
    *,
    min_similarity: float = 0.5,
    low_similarity: float | None = None,
    low_weight: float = 0.1,
    fallback_ratio: float | None = FALLBACK_RATIO,
) -> np.ndarray:
    """(T,) ranking scores of the tiles of a (T, K, D) stack for (N, D) unit photo descriptors.

    Score = mutual neighbours above ``min_similarity``, plus ``low_weight`` x those above ``low_similarity``
    (when given): the strict count separates the true tile from chance neighbours; the weak term still ranks
    tiles when a hard photo (blur, noise) has almost no strong neighbour anywhere. When NO tile scores above
    zero (a photo seen at another scale or season than the map, whose true neighbours all lie below the
    floors), the floors give way to Lowe's ratio test (``fallback_ratio``): the score is then
    ``FALLBACK_WEIGHT`` x the mutual neighbours that pass it, so an empty ranking never hides tiles that do
    share distinctive neighbours with the photo. Plain mutual neighbours without a floor would not do: chance
    ones reach 60 % of the true tile's count on random descriptors, ratio-tested ones under 2 % (tested). The
    weight puts a fallback neighbour 130x below a strict one (1 + ``low_weight``), so where several views of
    one photo are pooled, a view that passes the floors outranks one that needs the fallback.
    """
    if low_similarity is None or low_similarity >= min_similarity or low_weight <= 0:
        scores = mutual_nn_counts(photo_descriptors, stack, min_similarity=min_similarity).astype(np.float64)
    else:
        both = mutual_nn_counts_at(photo_descriptors, stack, (min_similarity, low_similarity))
        scores = both[0] + low_weight * both[1]
    if fallback_ratio is not None and len(scores) and not scores.any():
        scores = FALLBACK_WEIGHT * mutual_nn_counts_at(
            photo_descriptors, stack, (-2.0,), ratio=fallback_ratio
        )[0].astype(np.float64)
    return scores


def rank_tiles(
    photo: Features,
    candidates: Sequence[str],
    index: DescriptorIndex,
    *,
    max_photo_keypoints: int = 1024,
    min_similarity: float = 0.5,
    low_similarity: float | None = None,
    low_weight: float = 0.1,
    fallback_ratio: float | None = FALLBACK_RATIO,
) -> list[TileScore]:
    """Score the ``candidates`` tiles for ``photo`` (:func:`tile_scores`); best first. Unknown ids are ignored."""
    if len(photo) == 0 or not candidates:
        return [TileScore(t, 0.0) for t in candidates]
    pos = [index.position[t] for t in candidates if t in index.position]
    return score_stack(
        photo, [index.tile_ids[i] for i in pos], index.stack[pos], max_photo_keypoints=max_photo_keypoints,
        min_similarity=min_similarity, low_similarity=low_similarity, low_weight=low_weight,
        fallback_ratio=fallback_ratio,
    )  # fmt: skip


def score_stack(
    photo: Features, tile_ids: Sequence[str], stack: np.ndarray, *, max_photo_keypoints: int, **floors: Any
) -> list[TileScore]:
    """:func:`tile_scores` of the tiles ``tile_ids`` of ``stack`` for the photo's strongest descriptors, best first
    (``floors``: the keyword options of :func:`tile_scores`)."""
    desc = np.asarray(photo.descriptors[photo.strongest(max_photo_keypoints)], np.float32)
    counts = tile_scores(desc, stack, **floors)
    return sorted((TileScore(t, float(c)) for t, c in zip(tile_ids, counts, strict=True)), key=lambda s: -s.score)


class CoarseWindow(NamedTuple):
    """What :func:`coarse_windows` found: keypoint masks, and the mutual neighbours it was fitted on."""

    photo_keep: np.ndarray  # (N,) bool over the photo's keypoints
    tile_keep: np.ndarray  # (M,) bool over the tile's keypoints
    photo_idx: np.ndarray  # (K,) indices of mutual nearest neighbours (similarity above the floor)
    tile_idx: np.ndarray  # (K,)


def coarse_windows(
    photo: Features,
    tile: Features,
    *,
    max_photo_keypoints: int = 1024,
    min_similarity: float = 0.5,
    min_inliers: int = 8,
    grow: float = 0.35,
    photo_margin: float = 0.1,
) -> CoarseWindow | None:
    """Where in ``tile`` the photo probably lies, from descriptors alone: a :class:`CoarseWindow` (boolean
    masks over the photo's and the tile's keypoints, and the mutual neighbours), or ``None`` when it cannot tell.

    Mutual nearest neighbours between the photo's strongest descriptors and ALL of the tile's cached
    descriptors, and a RANSAC similarity transform on them (``cv2.estimateAffinePartial2D``). ``tile_keep``:
    the tile keypoints inside the photo's bounding box mapped into the tile, grown by ``grow`` of its size on
    each side (the full matcher then only sees the tile's keypoints near the photo: several times faster on a
    1400 x 1200 tile, and no true match lost). ``photo_keep``: the photo keypoints that the transform maps
    inside the tile's image, grown by ``photo_margin`` of its size on each side (where a photo about as large
    as a tile overlaps several, its keypoints off this tile cannot match here).
    """
    import cv2

    if len(photo) < min_inliers or len(tile) < min_inliers:
        return None
    order = photo.strongest(max_photo_keypoints)
    p = np.asarray(photo.descriptors[order], np.float32)
    t = np.asarray(tile.descriptors, np.float32)
    sim = p @ t.T
    nn_p = sim.argmax(axis=1)
    nn_t = sim.argmax(axis=0)
    mutual = (nn_t[nn_p] == np.arange(len(p))) & (sim[np.arange(len(p)), nn_p] > min_similarity)
    if mutual.sum() < min_inliers:
        return None
    src = photo.keypoints[order][mutual].astype(np.float32)
    dst = tile.keypoints[nn_p[mutual]].astype(np.float32)
    m, inl = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=12.0, maxIters=500)
    if m is None or inl is None or int(inl.sum()) < min_inliers:
        return None
    w, h = photo.image_size
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    q = corners @ m[:, :2].T + m[:, 2]
    lo, hi = q.min(axis=0), q.max(axis=0)
    size = hi - lo
    if not np.all(np.isfinite(size)) or np.any(size <= 1):
        return None
    lo, hi = lo - grow * size, hi + grow * size
    kp = tile.keypoints
    tile_keep = (kp[:, 0] >= lo[0]) & (kp[:, 0] <= hi[0]) & (kp[:, 1] >= lo[1]) & (kp[:, 1] <= hi[1])
    tw, th = tile.image_size
    mx, my = photo_margin * tw, photo_margin * th
    pq = photo.keypoints.astype(np.float64) @ m[:, :2].T + m[:, 2]
    photo_keep = (pq[:, 0] >= -mx) & (pq[:, 0] <= tw + mx) & (pq[:, 1] >= -my) & (pq[:, 1] <= th + my)
    if tile_keep.sum() < min_inliers or photo_keep.sum() < min_inliers:
        return None
    return CoarseWindow(photo_keep, tile_keep, order[mutual], nn_p[mutual])


class TileRanker:
    """The ranking stage: ``(photo_features, candidate_ids) -> list[TileScore]``, best first.

    Every score is exact (:func:`tile_scores` over each tile's ``rank_tile_keypoints`` strongest cached
    descriptors, as :class:`RankingConfig` says). Without a tile ``index`` the tiles' descriptors are one dense
    stack (:class:`DescriptorIndex`, built on first use: the features may be lazy). With one, the features are
    read lazily (a large map), each tile's strongest descriptors are kept in a bounded cache, and a candidate set
    of more than ``index_exact_below`` tiles is first shortlisted by the index to ``index_shortlist`` tiles (at
    least ``top_k``).
    """

    MAX_CACHED_TILES = 256  # with an index: tiles whose strongest descriptors are kept (flight memory is bounded)

    def __init__(
        self,
        tile_features: Mapping[str, Features],
        tile_ids: Sequence[str],
        config: RankingConfig,
        min_similarity: float,
        *,
        index: TileIndex | None = None,
        shortlist: ShortlistConfig | None = None,
    ) -> None:
        self.tile_features = tile_features
        self.tile_ids = list(tile_ids)
        self.config = config
        self.min_similarity = min_similarity
        self.tile_index = index
        self.shortlist = shortlist or ShortlistConfig()
        self._dense: DescriptorIndex | None = None
        self._strong: dict[str, np.ndarray] = {}
        self.last_searched = 0  # tiles the last call considered (for benchmarks and tests)

    @property
    def index(self) -> DescriptorIndex:
        """The dense descriptor stack of the tiles (built on first use)."""
        if self._dense is None:
            feats = {tid: self.tile_features[tid] for tid in self.tile_ids}
            self._dense = DescriptorIndex(feats, max_keypoints=self.config.rank_tile_keypoints)
        return self._dense

    def reuse_descriptors(self, other: TileRanker) -> None:
        """Take ``other``'s descriptor stacks (the same tiles and ``rank_tile_keypoints``): a new configuration
        need not read them again."""
        self._dense, self._strong = other._dense, other._strong

    def _tile_descriptors(self, tid: str) -> np.ndarray:
        d = self._strong.get(tid)
        if d is None:
            f = self.tile_features[tid]
            d = np.asarray(f.descriptors, np.float32)[f.strongest(self.config.rank_tile_keypoints)]
            if len(self._strong) >= self.MAX_CACHED_TILES:
                self._strong.clear()
            self._strong[tid] = d
        return d

    def _stack(self, tiles: Sequence[str]) -> tuple[list[str], np.ndarray]:
        """The known ones of ``tiles`` and their (T, K, D) stack of strongest descriptors (with an index)."""
        known = [t for t in tiles if t in self.tile_features]
        descs = [self._tile_descriptors(t) for t in known]
        dim = descs[0].shape[1] if descs and descs[0].ndim == 2 else 1
        stack = np.zeros((len(known), max([1, *(len(d) for d in descs)]), dim), np.float32)
        for i, d in enumerate(descs):
            stack[i, : len(d)] = d
        return known, stack

    def exact(self, photo: Features, tiles: Sequence[str]) -> list[TileScore]:
        """Exact scores of ``tiles`` (unknown ids ignored), best first."""
        cfg = self.config
        floors = {"min_similarity": self.min_similarity, "low_similarity": cfg.rank_low_similarity,
                  "low_weight": cfg.rank_low_weight, "fallback_ratio": cfg.rank_fallback_ratio}
        if self.tile_index is None:
            return rank_tiles(photo, tiles, self.index, max_photo_keypoints=cfg.rank_photo_keypoints, **floors)
        if len(photo) == 0 or not tiles:
            return [TileScore(t, 0.0) for t in tiles]
        known, stack = self._stack(tiles)
        return score_stack(photo, known, stack, max_photo_keypoints=cfg.rank_photo_keypoints, **floors)

    def __call__(self, photo: Features, candidates: Collection[str]) -> list[TileScore]:
        cand = list(candidates)
        self.last_searched = len(cand)
        if self.tile_index is None or len(cand) <= self.shortlist.index_exact_below:
            return self.exact(photo, cand)
        allowed = None if len(cand) >= len(self.tile_index) else cand
        top = max(self.shortlist.index_shortlist, self.config.top_k)
        return self.exact(photo, [t for t, _ in self.tile_index.rank(photo, top_k=top, allowed=allowed)])
