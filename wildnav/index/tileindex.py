"""A global candidate-ranking index over every tile's cached descriptors (FAISS).

Ranking a photo against every tile with a dense matrix product costs ``tiles x keypoints``. The index
instead holds the strongest ``max_per_tile`` descriptors of every tile in one FAISS inverted-file index
(``IVF<nlist>,SQ4`` by default, ``nlist`` growing with the square root of the number of vectors, so a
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

A flight bundle holds the index without its codes (:mod:`wildnav.index.compact`).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Collection, Iterable, Mapping
from typing import Any

import numpy as np

from wildnav.atomic import atomic_path, write_json_atomic
from wildnav.errors import BundleError, InvalidInputError, MapFormatError
from wildnav.features.base import Features
from wildnav.features.cache import read_tile_features
from wildnav.features.loading import get_extractor
from wildnav.index.compact import load_compact
from wildnav.index.meta import (
    FeatureLoader,
    IndexConfig,
    IndexedTile,
    IndexMeta,
    StaleIndexError,
    cache_stat,
    faiss_module,
    index_factory_string,
    index_paths,
    index_vectors,
    nlist_of,
    strongest_rows,
)
from wildnav.index.ondisk import OnDiskLists
from wildnav.mapformat import INDEX_LISTS, INDEX_TRAINED, MapFolder, MapManifest, TileRecord, sha256_file

log = logging.getLogger(__name__)


def default_loader(folder: MapFolder, conf: str) -> FeatureLoader:
    """Read validated caches through :mod:`wildnav.features.cache` with the named extractor."""
    extractor = get_extractor(conf)
    return lambda tile: read_tile_features(folder, tile, extractor)


def _check_codec(faiss: Any, dim: int, codec: str) -> None:
    """One clear error for a codec FAISS cannot build for ``dim``-d vectors."""
    try:
        faiss.index_factory(dim, f"IVF8,{codec}", faiss.METRIC_L2)
    except RuntimeError:
        raise InvalidInputError(f"index codec {codec!r} is not a FAISS codec for {dim}-d vectors (e.g. SQ8, SQ6, "
                                "SQ4, PQ32, Flat)") from None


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
    faiss = faiss_module()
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
        size, mtime = cache_stat(path)
        digest = sha256_file(path)
        feats = load(tile)
        desc = index_vectors(feats.scores, feats.descriptors, cfg.max_per_tile)
        if desc.ndim != 2:
            raise MapFormatError(f"tile {tile.id}: descriptors have shape {desc.shape}")
        if desc.shape[0]:
            if dim and desc.shape[1] != dim:
                raise MapFormatError(f"tile {tile.id}: descriptor size {desc.shape[1]} != {dim}")
            if not dim:  # the first tile's descriptors: the codec is checked before the others are read
                _check_codec(faiss, desc.shape[1], cfg.codec)
            dim = desc.shape[1]
            chunks.append(desc)
        entries.append(IndexedTile(tile.id, start, int(desc.shape[0]), digest, size, mtime))
        start += int(desc.shape[0])
    if not dim:
        raise MapFormatError(f"no descriptors in any {conf} cache of {folder.root}: nothing to index")
    vectors = np.concatenate(chunks)
    factory = index_factory_string(len(vectors), dim, cfg)
    index = faiss.index_factory(dim, factory, faiss.METRIC_L2)
    if not index.is_trained:
        rng = np.random.default_rng(cfg.seed)
        ntrain = min(len(vectors), max(64 * nlist_of(index), 20_000))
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


class TileIndex:
    """A loaded tile index: rank tiles for a photo's features."""

    def __init__(self, index: Any, meta: IndexMeta, config: IndexConfig | None = None) -> None:
        self.index = index
        self.meta = meta
        self.config = config or IndexConfig()
        self.tile_ids = [t.id for t in meta.tiles]
        counts = np.array([t.count for t in meta.tiles], np.float64)
        # the tile of every vector: int32 (3.5 MB for the 1,000-tile map's 866,000 vectors, half of int64)
        self.vector_tile = np.repeat(np.arange(len(counts), dtype=np.int32), counts.astype(np.int64))
        self.starts = np.array([t.start for t in meta.tiles], np.int64)
        self.counts = counts.astype(np.int64)
        mean = counts[counts > 0].mean() if (counts > 0).any() else 1.0
        self.norm = 1.0 / np.sqrt(np.maximum(counts, 1.0) / mean)
        self._pos = {tid: i for i, tid in enumerate(self.tile_ids)}
        ivf = faiss_module().try_extract_index_ivf(index)
        self.is_ivf = ivf is not None
        if ivf is not None:
            ivf.nprobe = self.config.nprobe
            if self.config.lists_on_disk and ivf.ntotal:
                self.index = OnDiskLists(index)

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
        faiss = faiss_module()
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
        faiss = faiss_module()
        ids = [np.arange(self.starts[i], self.starts[i] + self.counts[i]) for i in
               (self._pos[t] for t in allowed if t in self._pos)]
        flat = np.concatenate(ids) if ids else np.zeros(0, np.int64)
        return faiss.IDSelectorBatch(flat.astype(np.int64))

    def scores(self, features: Features, allowed: Collection[str] | None = None) -> np.ndarray:
        """Vote score of every tile (index order) for a photo's features; tiles outside ``allowed`` score 0."""
        faiss = faiss_module()
        cfg = self.config
        out = np.zeros(len(self.tile_ids), np.float64)
        if len(features) == 0:
            return out
        keep = strongest_rows(features.scores, cfg.max_queries)
        q = np.ascontiguousarray(np.asarray(features.descriptors, np.float32)[keep])
        k = min(cfg.neighbours, self.index.ntotal)
        if allowed is not None:
            sel = self._selector(allowed)
            params = (faiss.SearchParametersIVF(sel=sel, nprobe=cfg.nprobe) if self.is_ivf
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
        return rebuild_index(folder, manifest, conf, config_hash, exc, loader=loader, config=config)


def rebuild_index(
    folder: MapFolder,
    manifest: MapManifest,
    conf: str,
    config_hash: str,
    reason: StaleIndexError,
    *,
    loader: FeatureLoader | None = None,
    config: IndexConfig | None = None,
) -> TileIndex:
    """Build the index that ``reason`` refused, and load it; a bundle file (read-only) is refused instead."""
    if folder.read_only:
        raise StaleIndexError(f"{reason} (a bundle file is read-only: pack it from a map with a fresh index)") \
            from reason
    log.warning("%s: rebuilding", reason)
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
        faiss_module().omp_set_num_threads(n)
