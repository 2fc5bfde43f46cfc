"""A global candidate-ranking index over every tile's cached descriptors (FAISS).

Ranking a photo against every tile with a dense matrix product costs ``tiles x keypoints``. The index
instead holds the strongest ``max_per_tile`` descriptors of every tile in one FAISS inverted-file index
(``IVF<nlist>,SQ8`` by default, ``nlist`` growing with the square root of the number of vectors, so a
query scans a number of vectors that grows sub-linearly with the map). A photo's descriptors vote for the
tiles of their nearest neighbours; each query descriptor spreads one vote over the distinct tiles it hits
(an idf-like weight: a descriptor that is near many tiles says little), and a tile's votes are divided by
the square root of its share of the index (so tiles with many keypoints do not win by size).

On disk, beside the caches it indexes::

    features/<conf>/index.faiss   the FAISS index (vector id = row in the tile-id table)
    features/<conf>/index.json    format, version, conf name and hash, index settings, and per tile:
                                  id, first vector, vector count, cache sha256, size and mtime

An index whose tile set, cache checksums or configuration differ from the map's is refused
(:class:`StaleIndexError`); ``tilegen index`` rebuilds it. Cache files are compared by size and
modification time first and hashed only when those differ (``verify="full"`` hashes every file).

The index's vectors are rows of the caches it indexes, so a flight bundle does not carry them twice: it holds
the index *without its codes* (:func:`split_index`)::

    features/<conf>/index.trained.faiss   the trained, empty index (coarse centroids, codec parameters)
    features/<conf>/index.lists.npy       the inverted list of every vector, in vector order (IVF only)

and :meth:`TileIndex.load` re-encodes the vectors from the caches into the same lists (:func:`join_index`), which
gives the packed index byte for byte (``tilegen pack`` checks it, and records the index's sha256 for
``tilegen verify``).
"""

from __future__ import annotations

import hashlib
import io
import logging
import math
import os
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wildnav.atomic import atomic_path, write_json_atomic
from wildnav.errors import BundleError, CacheMismatchError, MapFormatError
from wildnav.features.base import Features
from wildnav.mapformat import (
    INDEX_FILE,
    INDEX_LISTS,
    INDEX_META,
    INDEX_TRAINED,
    MapFolder,
    MapManifest,
    TileRecord,
    open_map,
    sha256_file,
)

log = logging.getLogger(__name__)

INDEX_FORMAT = "wildnav-tile-index"
INDEX_VERSION = 1

FeatureLoader = Callable[[TileRecord], Features]


class StaleIndexError(CacheMismatchError):
    """The saved index does not describe the map's current caches (or is missing or unreadable)."""


@dataclass(frozen=True)
class IndexConfig:
    """How the index is built and searched (the build part is recorded in ``index.json``)."""

    max_per_tile: int = 1024  # strongest descriptors of each tile kept in the index
    codec: str = "SQ8"  # FAISS vector codec after the IVF coarse quantizer ("Flat", "SQ8", "PQ32", ...)
    nlist: int | None = None  # IVF lists; None: ~2 sqrt(N), at most N / 39
    flat_below: int = 4096  # fewer vectors than this: exact flat search, no training
    nprobe: int = 12  # lists visited per query
    neighbours: int = 8  # nearest neighbours per query descriptor
    max_queries: int = 1024  # strongest photo descriptors used to rank
    max_sq_dist: float = 0.8  # squared L2 between unit descriptors (cosine >= 0.6) to count a vote
    seed: int = 1234

    def build_settings(self) -> dict[str, Any]:
        return {"max_per_tile": self.max_per_tile, "codec": self.codec, "nlist": self.nlist,
                "flat_below": self.flat_below, "seed": self.seed}


@dataclass
class IndexedTile:
    """One tile's entry in ``index.json``."""

    id: str
    start: int
    count: int
    cache_sha256: str
    cache_size: int
    cache_mtime_ns: int


@dataclass
class IndexMeta:
    """``index.json``."""

    conf: str
    config_hash: str
    dim: int
    factory: str
    settings: dict[str, Any]
    tiles: list[IndexedTile] = field(default_factory=list)
    format: str = INDEX_FORMAT
    version: int = INDEX_VERSION

    @property
    def total(self) -> int:
        return sum(t.count for t in self.tiles)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["tiles"] = [asdict(t) for t in self.tiles]
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> IndexMeta:
        if d.get("format") != INDEX_FORMAT:
            raise StaleIndexError(f"not a wildnav tile index (format={d.get('format')!r})")
        if d.get("version") != INDEX_VERSION:
            raise StaleIndexError(f"tile index version {d.get('version')} is not {INDEX_VERSION}")
        try:
            return cls(
                conf=str(d["conf"]),
                config_hash=str(d["config_hash"]),
                dim=int(d["dim"]),
                factory=str(d["factory"]),
                settings=dict(d["settings"]),
                tiles=[IndexedTile(**t) for t in d["tiles"]],
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise StaleIndexError(f"malformed {INDEX_META}: {exc!r}") from exc


def index_paths(folder: MapFolder, conf: str) -> tuple[Path, Path]:
    """(index.faiss, index.json) of a map's ``conf`` caches."""
    d = folder.features_dir(conf)
    return d / INDEX_FILE, d / INDEX_META


def _faiss() -> Any:
    import faiss  # imported lazily: it is only needed when an index is built or used

    return faiss


def _factory(n: int, dim: int, cfg: IndexConfig) -> str:
    if n < cfg.flat_below:
        return "Flat"
    nlist = cfg.nlist or int(2 * math.sqrt(n))
    nlist = max(8, min(nlist, n // 39))
    return f"IVF{nlist},{cfg.codec}"


def strongest(features: Features, limit: int) -> np.ndarray:
    """Row indices of the ``limit`` highest-scoring keypoints (all when fewer)."""
    return strongest_rows(features.scores, limit)


def strongest_rows(scores: np.ndarray, limit: int) -> np.ndarray:
    """Indices of the ``limit`` highest of ``scores`` (all when fewer)."""
    n = len(scores)
    if n <= limit:
        return np.arange(n)
    return np.argpartition(-np.asarray(scores, np.float32), limit - 1)[:limit]


def index_vectors(scores: np.ndarray, descriptors: np.ndarray, max_per_tile: int) -> np.ndarray:
    """The rows of one tile's descriptors that its index holds: the strongest ``max_per_tile``, float32."""
    desc = np.asarray(descriptors, np.float32)
    return np.ascontiguousarray(desc[strongest_rows(scores, max_per_tile)])


def _cache_stat(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_size, st.st_mtime_ns


def default_loader(folder: MapFolder, conf: str) -> FeatureLoader:
    """Read validated caches through :mod:`wildnav.features.cache` with the named extractor."""
    from wildnav.features import get_extractor
    from wildnav.features.cache import read_tile_features

    extractor = get_extractor(conf)
    return lambda tile: read_tile_features(folder, tile, extractor)


def build_index(
    folder: MapFolder,
    manifest: MapManifest,
    conf: str,
    config_hash: str,
    *,
    loader: FeatureLoader | None = None,
    config: IndexConfig | None = None,
    progress: Callable[[Iterable[TileRecord]], Iterable[TileRecord]] | None = None,
) -> IndexMeta:
    """Build and save the tile index of ``folder``'s ``conf`` caches; return its metadata.

    ``loader`` reads one tile's (validated) features; by default the feature-cache API. Tiles without a
    cache file are an error (run ``tilegen features`` first).
    """
    faiss = _faiss()
    cfg = config or IndexConfig()
    load = loader or default_loader(folder, conf)
    tiles_iter: Iterable[TileRecord] = progress(manifest.tiles) if progress else manifest.tiles
    chunks: list[np.ndarray] = []
    entries: list[IndexedTile] = []
    start = 0
    dim = 0
    for tile in tiles_iter:
        path = folder.cache_path(conf, tile.id)
        if not path.is_file():
            raise MapFormatError(
                f"tile {tile.id} has no {conf} feature cache; run: "
                f"tilegen features --map {folder.root} --extractor {conf}"
            )
        size, mtime = _cache_stat(path)
        digest = sha256_file(path)
        feats = load(tile)
        desc = index_vectors(feats.scores, feats.descriptors, cfg.max_per_tile)
        if desc.ndim != 2:
            raise MapFormatError(f"tile {tile.id}: descriptors have shape {desc.shape}")
        if desc.shape[0]:
            if dim and desc.shape[1] != dim:
                raise MapFormatError(f"tile {tile.id}: descriptor size {desc.shape[1]} != {dim}")
            dim = desc.shape[1]
            chunks.append(desc)
        entries.append(IndexedTile(tile.id, start, int(desc.shape[0]), digest, size, mtime))
        start += int(desc.shape[0])
    if not dim:
        raise MapFormatError(f"no descriptors in any {conf} cache of {folder.root}: nothing to index")
    vectors = np.concatenate(chunks)
    factory = _factory(len(vectors), dim, cfg)
    index = faiss.index_factory(dim, factory, faiss.METRIC_L2)
    if not index.is_trained:
        rng = np.random.default_rng(cfg.seed)
        ntrain = min(len(vectors), max(64 * _nlist(index), 20_000))
        sample = vectors[rng.choice(len(vectors), ntrain, replace=False)] if ntrain < len(vectors) else vectors
        index.train(sample)
    index.add(vectors)
    meta = IndexMeta(conf, config_hash, dim, factory, cfg.build_settings(), entries)
    faiss_path, meta_path = index_paths(folder, conf)
    with atomic_path(faiss_path) as tmp:
        faiss.write_index(index, str(tmp))
    write_json_atomic(meta_path, meta.to_json())  # written last: an index.json always names a complete index
    log.info("indexed %d descriptors of %d tiles (%s)", len(vectors), len(entries), factory)
    return meta


def split_index(index: Any) -> tuple[bytes, bytes] | None:
    """An index as (trained, lists): the serialized index emptied of its vectors, and the inverted list of
    every vector (``.npy`` bytes; empty for a flat index). None for an index of another kind."""
    faiss = _faiss()
    if isinstance(index, faiss.IndexIVF):
        assign = np.full(index.ntotal, -1, np.int64)
        for lst in range(index.nlist):
            n = index.invlists.list_size(lst)
            if n:
                assign[faiss.rev_swig_ptr(index.invlists.get_ids(lst), n)] = lst
        if (assign < 0).any():
            return None  # ids that are not 0..ntotal-1 (never written by build_index)
        lists = assign.astype(np.uint16 if index.nlist <= 65536 else np.int64)
    elif isinstance(index, faiss.IndexFlat):
        lists = np.zeros(0, np.uint16)
    else:
        return None
    empty = faiss.deserialize_index(faiss.serialize_index(index))
    empty.reset()
    buf = io.BytesIO()
    np.save(buf, lists)
    return faiss.serialize_index(empty).tobytes(), buf.getvalue()


def join_index(trained: bytes, lists: np.ndarray, vectors: Iterable[np.ndarray], batch: int = 1 << 16) -> Any:
    """The index :func:`split_index` split, with ``vectors`` (chunks, in vector order) re-encoded into it
    (``batch`` vectors per FAISS call: each call has a fixed cost, ~4 ms on 2 cores)."""
    faiss = _faiss()
    index = faiss.deserialize_index(np.frombuffer(trained, np.uint8))
    ivf = index if isinstance(index, faiss.IndexIVF) else None
    done = waiting = 0
    pending: list[np.ndarray] = []

    def flush() -> None:
        nonlocal done, waiting
        x = np.ascontiguousarray(np.concatenate(pending) if len(pending) > 1 else pending[0], np.float32)
        pending.clear()
        waiting = 0
        if ivf is None:
            index.add(x)
        else:
            if done + len(x) > len(lists):
                raise StaleIndexError(f"{INDEX_LISTS} names {len(lists)} vectors, the caches give more")
            assign = np.ascontiguousarray(lists[done: done + len(x)], np.int64)
            ivf.add_core(len(x), faiss.swig_ptr(x), None, faiss.swig_ptr(assign))
        done += len(x)

    for chunk in vectors:
        if len(chunk):
            pending.append(chunk)
            waiting += len(chunk)
        if waiting >= batch:
            flush()
    if pending:
        flush()
    if ivf is not None and done != len(lists):
        raise StaleIndexError(f"{INDEX_LISTS} names {len(lists)} vectors, the caches give {done}")
    return index


def rejoin_index(folder: MapFolder, meta: IndexMeta, trained: bytes, lists_npy: bytes) -> Any:
    """The index :func:`split_index` gave as ``trained`` and ``lists_npy``, its vectors read again from the
    caches of ``folder`` that ``meta`` indexes."""
    lists = np.load(io.BytesIO(lists_npy), allow_pickle=False)
    return join_index(trained, lists, cached_index_vectors(folder, meta))


def index_sha256(index: Any) -> str:
    """sha256 of an index as FAISS writes it (what ``index.faiss`` holds)."""
    return hashlib.sha256(_faiss().serialize_index(index)).hexdigest()


def cached_index_vectors(folder: MapFolder, meta: IndexMeta) -> Iterable[np.ndarray]:
    """Each indexed tile's index vectors, read from its cache (as :func:`build_index` took them)."""
    from wildnav.features.cache import read_scored_descriptors

    per_tile = int(meta.settings.get("max_per_tile", IndexConfig.max_per_tile))
    for t in meta.tiles:
        vec = index_vectors(*read_scored_descriptors(folder.cache_path(meta.conf, t.id), folder), per_tile)
        if len(vec) != t.count or (len(vec) and vec.shape[1] != meta.dim):
            raise StaleIndexError(f"cache of tile {t.id} gives {len(vec)} index vectors, {INDEX_META} names {t.count}")
        yield vec


def _nlist(index: Any) -> int:
    faiss = _faiss()
    ivf = faiss.try_extract_index_ivf(index)
    return int(ivf.nlist) if ivf is not None else 1


def check_index(
    meta: IndexMeta, folder: MapFolder, manifest: MapManifest, conf: str, config_hash: str, *, verify: str = "stat"
) -> None:
    """Raise :class:`StaleIndexError` unless ``meta`` describes the map's current ``conf`` caches.

    ``verify``: "stat" hashes a cache only when its size or mtime changed; "full" hashes every cache.
    """
    fix = f"rebuild it: tilegen index --map {folder.root} --extractor {conf}"
    if meta.conf != conf or meta.config_hash != config_hash:
        raise StaleIndexError(
            f"the tile index was built for {meta.conf} (hash {meta.config_hash}), "
            f"not {conf} (hash {config_hash}); {fix}"
        )
    indexed = {t.id: t for t in meta.tiles}
    current = {t.id for t in manifest.tiles}
    if set(indexed) != current:
        added, removed = len(current - set(indexed)), len(set(indexed) - current)
        raise StaleIndexError(f"the tile index is stale ({added} tiles added, {removed} removed since); {fix}")
    for t in meta.tiles:
        path = folder.cache_path(conf, t.id)
        try:
            size, mtime = folder.file_stat(path)
        except OSError as exc:
            raise StaleIndexError(f"cache of tile {t.id} is missing ({exc.strerror}); {fix}") from exc
        changed = verify == "full" or size != t.cache_size or mtime != t.cache_mtime_ns
        if changed and (size != t.cache_size or folder.file_sha256(path) != t.cache_sha256):
            raise StaleIndexError(f"cache of tile {t.id} changed since the tile index was built; {fix}")


def load_compact(folder: MapFolder, meta: IndexMeta, trained_path: Path, lists_path: Path) -> Any:
    """A bundle's index without codes (:data:`INDEX_TRAINED`, :data:`INDEX_LISTS`), its vectors re-encoded from
    the caches (checked by :func:`check_index` first)."""
    try:
        index = rejoin_index(folder, meta, folder.read_bytes(trained_path), folder.read_bytes(lists_path))
    except BundleError:
        raise  # a damaged member is refused by name (so is a damaged cache: CacheCorruptError)
    except (RuntimeError, ValueError) as exc:
        raise StaleIndexError(f"cannot rebuild the {meta.conf} tile index from {trained_path.name}, "
                              f"{lists_path.name} and the caches: {str(exc).splitlines()[0]}") from exc
    if index.ntotal != meta.total or index.d != meta.dim:
        raise StaleIndexError(f"the rebuilt {meta.conf} index holds {index.ntotal} vectors, {INDEX_META} names "
                              f"{meta.total}")
    return index


class TileIndex:
    """A loaded tile index: rank tiles for a photo's features."""

    def __init__(self, index: Any, meta: IndexMeta, config: IndexConfig | None = None) -> None:
        self.index = index
        self.meta = meta
        self.config = config or IndexConfig()
        self.tile_ids = [t.id for t in meta.tiles]
        counts = np.array([t.count for t in meta.tiles], np.float64)
        self.vector_tile = np.repeat(np.arange(len(counts), dtype=np.int64), counts.astype(np.int64))
        self.starts = np.array([t.start for t in meta.tiles], np.int64)
        self.counts = counts.astype(np.int64)
        mean = counts[counts > 0].mean() if (counts > 0).any() else 1.0
        self.norm = 1.0 / np.sqrt(np.maximum(counts, 1.0) / mean)
        self._pos = {tid: i for i, tid in enumerate(self.tile_ids)}
        ivf = _faiss().try_extract_index_ivf(index)
        if ivf is not None:
            ivf.nprobe = self.config.nprobe

    def __len__(self) -> int:
        return len(self.tile_ids)

    @classmethod
    def load(
        cls,
        folder: MapFolder,
        manifest: MapManifest,
        conf: str,
        config_hash: str,
        *,
        config: IndexConfig | None = None,
        verify: str = "stat",
    ) -> TileIndex:
        """Load a saved index, refusing one that is missing, unreadable or stale."""
        import json

        faiss = _faiss()
        faiss_path, meta_path = index_paths(folder, conf)
        split = faiss_path.with_name(INDEX_TRAINED), faiss_path.with_name(INDEX_LISTS)
        compact = not folder.is_file(faiss_path) and all(folder.is_file(p) for p in split)
        if not folder.is_file(meta_path) or not (compact or folder.is_file(faiss_path)):
            raise StaleIndexError(
                f"{folder.root} has no {conf} tile index; "
                f"build it: tilegen index --map {folder.root} --extractor {conf}"
            )
        try:
            meta = IndexMeta.from_json(json.loads(folder.read_bytes(meta_path).decode("utf-8")))
        except BundleError:
            raise  # a damaged bundle member is refused, never worked around
        except (OSError, ValueError) as exc:
            raise StaleIndexError(f"cannot read {meta_path}: {exc}") from exc
        check_index(meta, folder, manifest, conf, config_hash, verify=verify)
        if compact:
            return cls(load_compact(folder, meta, *split), meta, config)
        try:
            if type(folder) is MapFolder:
                index = faiss.read_index(str(faiss_path))
            else:  # a bundle read in place: stream the member (checksummed as it is read) into FAISS
                with folder.open_file(faiss_path) as fh:
                    index = faiss.read_index(faiss.PyCallbackIOReader(fh.read))
        except RuntimeError as exc:
            raise StaleIndexError(f"cannot read {faiss_path}: {str(exc).splitlines()[0]}") from exc
        if index.ntotal != meta.total or index.d != meta.dim:
            raise StaleIndexError(f"{faiss_path} holds {index.ntotal} vectors, {meta_path} names {meta.total}")
        return cls(index, meta, config)

    def _selector(self, allowed: Collection[str]) -> Any:
        faiss = _faiss()
        ids = [np.arange(self.starts[i], self.starts[i] + self.counts[i]) for i in
               (self._pos[t] for t in allowed if t in self._pos)]
        flat = np.concatenate(ids) if ids else np.zeros(0, np.int64)
        return faiss.IDSelectorBatch(flat.astype(np.int64))

    def scores(self, features: Features, allowed: Collection[str] | None = None) -> np.ndarray:
        """Vote score of every tile (index order) for a photo's features; tiles outside ``allowed`` score 0."""
        faiss = _faiss()
        cfg = self.config
        out = np.zeros(len(self.tile_ids), np.float64)
        if len(features) == 0:
            return out
        keep = strongest(features, cfg.max_queries)
        q = np.ascontiguousarray(np.asarray(features.descriptors, np.float32)[keep])
        k = min(cfg.neighbours, self.index.ntotal)
        if allowed is not None:
            sel = self._selector(allowed)
            ivf = faiss.try_extract_index_ivf(self.index)
            params = (faiss.SearchParametersIVF(sel=sel, nprobe=cfg.nprobe) if ivf is not None
                      else faiss.SearchParameters(sel=sel))
            dist, ids = self.index.search(q, k, params=params)
        else:
            dist, ids = self.index.search(q, k)
        valid = (ids >= 0) & (dist <= cfg.max_sq_dist)
        tiles = np.where(valid, self.vector_tile[np.clip(ids, 0, None)], -1)
        # One vote per (query, tile); a query's vote is spread over the distinct tiles it hits.
        tiles.sort(axis=1)
        first = np.ones_like(tiles, bool)
        first[:, 1:] = tiles[:, 1:] != tiles[:, :-1]
        first &= tiles >= 0
        distinct = first.sum(axis=1, keepdims=True)
        weight = np.where(first, 1.0 / np.maximum(distinct, 1), 0.0)
        np.add.at(out, tiles[first], weight[first])
        return out * self.norm

    def rank(
        self, features: Features, top_k: int = 10, allowed: Collection[str] | None = None
    ) -> list[tuple[str, float]]:
        """The ``top_k`` tiles by vote score, best first, as ``(tile_id, score)``; zero-score tiles left out."""
        s = self.scores(features, allowed)
        k = min(top_k, len(s))
        if k <= 0:
            return []
        top = np.argpartition(-s, k - 1)[:k]
        top = top[np.argsort(-s[top], kind="stable")]
        return [(self.tile_ids[i], float(s[i])) for i in top if s[i] > 0]


def load_or_build(
    folder: MapFolder,
    manifest: MapManifest,
    conf: str,
    config_hash: str,
    *,
    loader: FeatureLoader | None = None,
    config: IndexConfig | None = None,
    rebuild_stale: bool = True,
) -> TileIndex:
    """Load the saved index; rebuild it first when missing or stale (and ``rebuild_stale``)."""
    try:
        return TileIndex.load(folder, manifest, conf, config_hash, config=config)
    except StaleIndexError as exc:
        if not rebuild_stale:
            raise
        log.warning("%s: rebuilding", exc)
    build_index(folder, manifest, conf, config_hash, loader=loader, config=config)
    return TileIndex.load(folder, manifest, conf, config_hash, config=config)


def features_loader_from(mapping: Mapping[str, Features]) -> FeatureLoader:
    """A loader over features already in memory (e.g. ``load_map_features``' result)."""
    return lambda tile: mapping[tile.id]


def set_threads(n: int | None) -> None:
    """Set FAISS' OpenMP threads (default: ``OMP_NUM_THREADS`` or all cores)."""
    if n is None:
        env = os.environ.get("OMP_NUM_THREADS")
        n = int(env) if env and env.isdigit() else None
    if n:
        _faiss().omp_set_num_threads(n)


class LazyTileFeatures(Mapping[str, Features]):
    """Tile id -> validated cached features, read on first use and kept in a bounded LRU (flight-time memory)."""

    def __init__(self, folder: MapFolder, manifest: MapManifest, extractor: Any, cache_tiles: int = 64) -> None:
        from collections import OrderedDict

        self.folder, self.extractor, self.cache_tiles = folder, extractor, cache_tiles
        self._tiles = {t.id: t for t in manifest.tiles}
        self._lru: OrderedDict[str, Features] = OrderedDict()
        self.reads = 0

    def __getitem__(self, tid: str) -> Features:
        f = self._lru.get(tid)
        if f is not None:
            self._lru.move_to_end(tid)
            return f
        from wildnav.features.cache import read_tile_features

        f = read_tile_features(self.folder, self._tiles[tid], self.extractor)
        self.reads += 1
        self._lru[tid] = f
        if len(self._lru) > self.cache_tiles:
            self._lru.popitem(last=False)
        return f

    def __contains__(self, tid: object) -> bool:
        return tid in self._tiles

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(self._tiles)

    def __len__(self) -> int:
        return len(self._tiles)


class IndexRanker:
    """A drop-in ``Localizer.ranker``: ``(photo_features, candidate_ids) -> list[TileScore]``, best first.

    Over the whole map (cold start) the FAISS index shortlists ``shortlist`` tiles, which are then re-scored
    exactly, as the exhaustive ranking does (:func:`wildnav.localize.ranking.tile_scores`). A small candidate set
    (a prior disc, tracking: at most ``exact_below`` tiles) skips the index and is scored exactly.
    """

    def __init__(
        self,
        index: TileIndex,
        tile_features: Mapping[str, Features],
        *,
        shortlist: int = 10,
        exact_below: int = 64,
        max_tile_keypoints: int = 1024,
        max_photo_keypoints: int = 1024,
        min_similarity: float = 0.5,
        low_similarity: float | None = None,
        low_weight: float = 0.1,
        fallback_ratio: float | None = None,
    ) -> None:
        self.index, self.tile_features = index, tile_features
        self.low_similarity, self.low_weight, self.fallback_ratio = low_similarity, low_weight, fallback_ratio
        self.shortlist, self.exact_below = shortlist, exact_below
        self.max_tile_keypoints, self.max_photo_keypoints = max_tile_keypoints, max_photo_keypoints
        self.min_similarity = min_similarity
        self._strong: dict[str, np.ndarray] = {}
        self.last_searched = 0  # tiles the last call considered (for benchmarks and tests)

    def _tile_desc(self, tid: str) -> np.ndarray:
        d = self._strong.get(tid)
        if d is None:
            f = self.tile_features[tid]
            d = np.asarray(f.descriptors, np.float32)[strongest(f, self.max_tile_keypoints)]
            if len(self._strong) >= 256:  # bounded: flight-time memory must not grow with the map
                self._strong.clear()
            self._strong[tid] = d
        return d

    def exact(self, photo: Features, tiles: Collection[str]) -> list[Any]:
        """Scores against ``tiles`` (:func:`wildnav.localize.ranking.tile_scores`, as the exhaustive ranking),
        best first."""
        from wildnav.localize.ranking import TileScore, tile_scores

        tiles = [t for t in tiles if t in self.tile_features]
        if not tiles or len(photo) == 0:
            return [TileScore(t, 0.0) for t in tiles]
        q = np.asarray(photo.descriptors, np.float32)[strongest(photo, self.max_photo_keypoints)]
        descs = [self._tile_desc(t) for t in tiles]
        k = max(1, max(len(d) for d in descs))
        stack = np.zeros((len(tiles), k, q.shape[1]), np.float32)
        for i, d in enumerate(descs):
            stack[i, : len(d)] = d
        counts = tile_scores(
            q, stack, min_similarity=self.min_similarity, low_similarity=self.low_similarity,
            low_weight=self.low_weight, fallback_ratio=self.fallback_ratio,
        )  # fmt: skip
        return sorted((TileScore(t, float(c)) for t, c in zip(tiles, counts, strict=True)), key=lambda s: -s.score)

    def __call__(self, photo: Features, candidates: Collection[str]) -> list[Any]:
        cand = list(candidates)
        if len(cand) <= self.exact_below:
            self.last_searched = len(cand)
            return self.exact(photo, cand)
        allowed = None if len(cand) >= len(self.index) else cand
        self.last_searched = len(cand)
        short = [t for t, _ in self.index.rank(photo, top_k=self.shortlist, allowed=allowed)]
        return self.exact(photo, short)


AUTO_INDEX_MIN_TILES = 64  # with --index left to auto, smaller maps without an index rank exhaustively quietly


#: Working sizes (tile widths) a photo of unknown footprint is tried at on a coarser pyramid level: together with
#: the base level's (0.35, 0.7) they cover footprints of ~0.3 to 1.5 tile widths (docs "wildnav run").
COARSE_UNKNOWN_SCALE_FRACTIONS = (1.0, 1.5)


def indexed_localizer(
    map_dir: str | Path,
    extractor: str | Any = "aliked",
    device: str = "cpu",
    use_index: bool | None = None,
    *,
    levels: bool | Sequence[str] = True,
    **conf: Any,
) -> tuple[Any, str]:
    """A :class:`wildnav.localize.Localizer` whose cold-start ranking uses the map's tile index.

    ``use_index``: True: use the index, building it first when missing or stale; None (auto): use it when a
    fresh one is saved, else rank exhaustively; False: rank exhaustively. With the index, tile caches are
    read lazily (bounded memory). Where the map holds other pyramid levels of the extractor (and
    ``levels``: True, or a list naming some of them), the result is a :class:`wildnav.levels.LevelledLocalizer`
    over them. ``extractor`` ``"aliked+disk"`` names a combination
    (:class:`wildnav.localize.fallback.FallbackLocalizer`: a photo the first cannot fix goes to the next). Returns
    the localizer and a one-line note on the ranking used.
    """
    from wildnav.levels import LevelledLocalizer, level_names
    from wildnav.localize import load_extractor
    from wildnav.localize.fallback import SEPARATOR, FallbackLocalizer

    if isinstance(extractor, str) and SEPARATOR in extractor:
        names = [n.strip() for n in extractor.split(SEPARATOR) if n.strip()]
        if len(names) < 2:
            from wildnav.errors import InvalidInputError

            raise InvalidInputError(f"--extractor {extractor!r}: name two extractors or more, e.g. aliked+disk")
        built = [indexed_localizer(map_dir, n, device, use_index, levels=levels, **conf) for n in names]
        notes = "; ".join(f"{n}: {note}" for n, (_, note) in zip(names, built, strict=True))
        return (FallbackLocalizer([loc for loc, _ in built], names),
                f"extractors {', then '.join(names)} (the next one on a no_fix); {notes}")

    folder = open_map(map_dir)
    manifest = folder.load()
    ext = load_extractor(extractor, device) if isinstance(extractor, str) else extractor
    loc, note = _level_localizer(folder, manifest, ext, device, use_index, conf)
    names = level_names(manifest, ext.name) if levels and isinstance(extractor, str) else [ext.name]
    absent = [n for n in names[1:] if not folder.is_dir(folder.features_dir(n))]
    if absent:  # a bundle packed for a mission's altitudes (tilegen pack --altitude) holds only the levels it needs
        log.info("map %s holds no %s caches: photos are matched on %s", map_dir, ", ".join(absent),
                 ", ".join(n for n in names if n not in absent))
        names = [n for n in names if n not in absent]
    if not isinstance(levels, bool):
        names = [n for i, n in enumerate(names) if i == 0 or n in levels]
    if len(names) == 1:
        return loc, note
    out = [loc]
    for name in names[1:]:
        coarser = not name.endswith("-native")  # the native level keeps the base's fractions, at its finer scale
        level_conf = {"unknown_scale_fractions": COARSE_UNKNOWN_SCALE_FRACTIONS, **conf} if coarser else dict(conf)
        out.append(_level_localizer(folder, manifest, load_extractor(name, device), device, use_index, level_conf,
                                    photo_extractor=ext)[0])  # fmt: skip
    return LevelledLocalizer(out), f"{note}; pyramid levels {', '.join(names)}"


def _level_localizer(
    folder: MapFolder,
    manifest: MapManifest,
    ext: Any,
    device: str,
    use_index: bool | None,
    conf: dict[str, Any],
    photo_extractor: Any = None,
) -> tuple[Any, str]:
    """One level's localizer (see :func:`indexed_localizer`)."""
    from wildnav.localize import Localizer

    map_dir = folder.root
    conf = {**conf, "photo_extractor": photo_extractor}
    if use_index is False:
        return Localizer(map_dir, ext, device, **conf), "ranking: exhaustive (--no-index)"
    try:
        index = TileIndex.load(folder, manifest, ext.name, ext.config_hash)
        note = f"ranking: tile index ({len(index)} tiles, {index.meta.total} vectors, {index.meta.factory})"
    except StaleIndexError as exc:
        if use_index is None:
            if len(manifest.tiles) >= AUTO_INDEX_MIN_TILES:
                log.warning("%s; ranking every tile instead (slower on a large map)", exc)
            return Localizer(map_dir, ext, device, **conf), f"ranking: exhaustive (no usable tile index: {exc})"
        from wildnav.features.cache import read_tile_features

        if folder.read_only:
            raise StaleIndexError(f"{exc} (a bundle file is read-only: pack it from a map with a fresh index)") from exc
        log.warning("%s: building it now", exc)
        build_index(folder, manifest, ext.name, ext.config_hash, loader=lambda t: read_tile_features(folder, t, ext))
        index = TileIndex.load(folder, manifest, ext.name, ext.config_hash)
        note = f"ranking: tile index, rebuilt ({len(index)} tiles, {index.meta.total} vectors)"
    lazy = LazyTileFeatures(folder, manifest, ext)
    loc = Localizer(map_dir, ext, device, tile_features=lazy, **conf)
    cfg = loc.config
    similarity = getattr(loc, "rank_min_similarity", None)  # the localizer's resolved floor, when it has one
    if similarity is None:
        similarity = cfg.rank_min_similarity if cfg.rank_min_similarity is not None else 0.5
    loc.ranker = IndexRanker(index, lazy, shortlist=max(10, cfg.top_k), max_tile_keypoints=cfg.rank_tile_keypoints,
                             max_photo_keypoints=cfg.rank_photo_keypoints, min_similarity=float(similarity),
                             low_similarity=cfg.rank_low_similarity, low_weight=cfg.rank_low_weight,
                             fallback_ratio=cfg.rank_fallback_ratio)
    return loc, note
