"""A tile index without its codes, for flight bundles: the trained empty index and each vector's inverted list.

The index's vectors are rows of the caches it indexes, so a bundle does not carry them twice::

    features/<conf>/index.trained.faiss   the trained, empty index (coarse centroids, codec parameters)
    features/<conf>/index.lists.npy       the inverted list of every vector, in vector order (IVF only)

:func:`load_compact` re-encodes the vectors from the caches into the same lists (:func:`join_index`), which gives
the packed index byte for byte (``tilegen pack`` checks it, and records the index's sha256 for ``tilegen verify``).
"""

from __future__ import annotations

import hashlib
import io
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from wildnav.errors import BundleError
from wildnav.features.cache import read_scored_descriptors
from wildnav.index.meta import IndexConfig, IndexMeta, StaleIndexError, faiss_module, index_vectors
from wildnav.mapformat import INDEX_LISTS, INDEX_META, MapFolder


def split_index(index: Any) -> tuple[bytes, bytes] | None:
    """An index as (trained, lists): the serialized index emptied of its vectors, and the inverted list of
    every vector (``.npy`` bytes; empty for a flat index). None for an index of another kind."""
    faiss = faiss_module()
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
    faiss = faiss_module()
    index = faiss.deserialize_index(np.frombuffer(trained, np.uint8))
    ivf = index if isinstance(index, faiss.IndexIVF) else None
    done = waiting = 0
    pending: list[np.ndarray] = []
    filled = presize_lists(ivf, lists) if ivf is not None else None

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
            if filled is None:
                ivf.add_core(len(x), faiss.swig_ptr(x), None, faiss.swig_ptr(assign))
            else:
                write_entries(ivf, x, assign, done, filled)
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
    if filled is not None:
        ivf.ntotal = done
    return index


def presize_lists(ivf: Any, lists: np.ndarray) -> np.ndarray | None:
    """Size every inverted list of the empty ``ivf`` to the vectors ``lists`` assigns it, and give the entries
    written so far per list (zeros); None when its lists are not FAISS's in-memory array lists.

    ``add_core`` appends entry by entry, and each list's vectors grow by doubling: up to twice the codes' size
    stays allocated (bench/RESULTS.md "memory": the 1,000-tile map's index took 200 MB of RSS for 111 MB of
    codes). Sized once, a list holds exactly its codes."""
    faiss = faiss_module()
    invlists = faiss.downcast_InvertedLists(ivf.invlists)
    if not isinstance(invlists, faiss.ArrayInvertedLists) or invlists.compute_ntotal() != 0:
        return None
    counts = np.bincount(np.asarray(lists, np.int64), minlength=ivf.nlist)
    if len(counts) != ivf.nlist:
        raise StaleIndexError(f"{INDEX_LISTS} names lists beyond the index's {ivf.nlist}")
    for lst in np.flatnonzero(counts):
        invlists.resize(int(lst), int(counts[lst]))
    return np.zeros(ivf.nlist, np.int64)


def write_entries(ivf: Any, x: np.ndarray, assign: np.ndarray, first_id: int, filled: np.ndarray) -> None:
    """Encode ``x`` (vectors ``first_id`` on, in their lists ``assign``) as ``add_core`` does and write them after
    the entries each list already holds (``filled``, updated): each list keeps its vectors in id order."""
    faiss = faiss_module()
    n = len(x)
    codes = np.empty((n, ivf.code_size), np.uint8)
    ivf.encode_vectors(n, faiss.swig_ptr(x), faiss.swig_ptr(assign), faiss.swig_ptr(codes))
    order = np.argsort(assign, kind="stable")
    ids = np.ascontiguousarray(order + first_id, np.int64)
    codes = np.ascontiguousarray(codes[order])
    found, starts, counts = np.unique(assign[order], return_index=True, return_counts=True)
    for lst, start, count in zip(found.tolist(), starts.tolist(), counts.tolist(), strict=True):
        ivf.invlists.update_entries(lst, int(filled[lst]), count, faiss.swig_ptr(ids[start:]),
                                    faiss.swig_ptr(codes[start:]))  # fmt: skip
        filled[lst] += count


def rejoin_index(folder: MapFolder, meta: IndexMeta, trained: bytes, lists_npy: bytes) -> Any:
    """The index :func:`split_index` gave as ``trained`` and ``lists_npy``, its vectors read again from the
    caches of ``folder`` that ``meta`` indexes."""
    lists = np.load(io.BytesIO(lists_npy), allow_pickle=False)
    return join_index(trained, lists, cached_index_vectors(folder, meta))


def index_sha256(index: Any) -> str:
    """sha256 of an index as FAISS writes it (what ``index.faiss`` holds)."""
    return hashlib.sha256(faiss_module().serialize_index(index)).hexdigest()


def cached_index_vectors(folder: MapFolder, meta: IndexMeta) -> Iterable[np.ndarray]:
    """Each indexed tile's index vectors, read from its cache (as :func:`build_index` took them)."""
    per_tile = int(meta.settings.get("max_per_tile", IndexConfig.max_per_tile))
    for t in meta.tiles:
        vec = index_vectors(*read_scored_descriptors(folder.cache_path(meta.conf, t.id), folder), per_tile)
        if len(vec) != t.count or (len(vec) and vec.shape[1] != meta.dim):
            raise StaleIndexError(f"cache of tile {t.id} gives {len(vec)} index vectors, {INDEX_META} names {t.count}")
        yield vec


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
