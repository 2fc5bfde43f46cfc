"""An IVF index whose inverted lists wait in a temporary file, read a shard of lists at a time by each search.

A flight searches the tile index at a cold start and a re-acquisition only, but held in memory its codes take a
sixth of the 1,000-tile flight's peak (bench/RESULTS.md "runtime"). :class:`OnDiskLists` moves them, once loaded,
into an unlinked temporary file (list by list: codes, then ids) and empties the index's lists. A search assigns the
queries to their lists once (the coarse quantizer), then fills the empty index with one shard of lists after another
(``shard_bytes`` of codes), searches each with FAISS's ``search_preassigned`` and keeps the ``k`` nearest over the
shards. Every vector is compared with the same query as in memory, so the neighbours are the same (tested), except
among vectors at exactly the same distance at the ``k``-th place (identical descriptors in two tiles), where the
smaller id is kept and FAISS keeps the one it met first. Costs, on bench_scale's 840,000 vectors (SQ4): a search of
a real view's descriptors 187 ms against 104 ms (the shards read and copied in), about 20 MB while it runs instead
of the 62 MB of codes and ids all along.
"""

from __future__ import annotations

import os
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np

from wildnav.index.meta import faiss_module

#: codes per shard: small against the codes it replaces, large enough that a search is a few FAISS calls
SHARD_BYTES = 8 << 20


class OnDiskLists:
    """``index`` (an IVF index, its lists in memory) with its lists moved to a temporary file: ``search`` as FAISS's."""

    def __init__(self, index: Any, *, shard_bytes: int = SHARD_BYTES, directory: str | Path | None = None) -> None:
        faiss = faiss_module()
        ivf = faiss.extract_index_ivf(index)
        self.index, self.ivf = index, ivf
        self.ntotal, self.d = int(index.ntotal), int(index.d)
        nlist, cs = int(ivf.nlist), int(ivf.code_size)
        lists = ivf.invlists
        self.sizes = np.array([lists.list_size(i) for i in range(nlist)], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(np.int64)
        # unlinked files, closed with the index: nothing is left behind, even after a crash
        self._codes = tempfile.TemporaryFile(dir=directory)  # noqa: SIM115
        self._ids = tempfile.TemporaryFile(dir=directory)  # noqa: SIM115
        for i in np.flatnonzero(self.sizes).tolist():
            n = int(self.sizes[i])
            self._codes.write(faiss.rev_swig_ptr(lists.get_codes(i), n * cs))  # views of the lists: no copy
            self._ids.write(faiss.rev_swig_ptr(lists.get_ids(i), n))
        self._codes.flush()
        self._ids.flush()
        self._lock = threading.Lock()
        self._empty = faiss.ArrayInvertedLists(nlist, cs)
        ivf.replace_invlists(self._empty, False)  # frees the lists in memory (the index owned them)
        per_shard = max(1, shard_bytes // max(cs, 1))
        self.shards: list[tuple[int, int]] = []
        first = 0
        while first < nlist:
            last = int(np.searchsorted(self.offsets, self.offsets[first] + per_shard, side="right")) - 1
            last = min(max(first + 1, last), nlist)
            self.shards.append((first, last))
            first = last

    def _shard_lists(self, first: int, last: int) -> Any:
        """The lists ``first`` to ``last`` (excluded) read back from the file into FAISS's in-memory lists."""
        faiss = faiss_module()
        cs = int(self.ivf.code_size)
        lo, hi = int(self.offsets[first]), int(self.offsets[last])
        codes = np.empty((hi - lo) * cs, np.uint8)
        ids = np.empty(hi - lo, np.int64)
        for fh, buf, unit in ((self._codes, codes, cs), (self._ids, ids, 8)):  # pread: no shared file offset
            if os.preadv(fh.fileno(), [memoryview(buf).cast("B")], lo * unit) != buf.nbytes:
                raise OSError("the tile index's list file was cut short")
        shard = faiss.ArrayInvertedLists(int(self.ivf.nlist), cs)
        for i in range(first, last):
            n = int(self.sizes[i])
            if n:
                s = int(self.offsets[i]) - lo
                shard.add_entries(i, n, faiss.swig_ptr(ids[s: s + n]), faiss.swig_ptr(codes[s * cs: (s + n) * cs]))
        return shard

    def search(self, x: np.ndarray, k: int, *, params: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest indexed vectors of each row of ``x``: (squared distances, ids), nearest first."""
        ivf = self.ivf
        nprobe = getattr(params, "nprobe", 0) or int(ivf.nprobe)
        q = np.ascontiguousarray(x, np.float32)
        coarse_d, coarse_i = ivf.quantizer.search(q, min(nprobe, int(ivf.nlist)))
        coarse_d = np.ascontiguousarray(coarse_d, np.float32)
        coarse_i = np.ascontiguousarray(coarse_i, np.int64)
        with self._lock:  # a search fills the index's lists: one at a time
            return self._search(q, k, coarse_d, coarse_i, params)

    def _search(self, q: np.ndarray, k: int, coarse_d: np.ndarray, coarse_i: np.ndarray,
                params: Any) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        faiss = faiss_module()
        ivf = self.ivf
        dist = np.full((len(q), k), np.inf, np.float32)
        ids = np.full((len(q), k), -1, np.int64)
        for first, last in self.shards:
            if self.offsets[last] == self.offsets[first]:
                continue
            shard = self._shard_lists(first, last)
            d_s = np.empty((len(q), k), np.float32)
            i_s = np.empty((len(q), k), np.int64)
            ivf.replace_invlists(shard, False)
            try:  # the C++ call: the Python wrapper of search_preassigned takes no search parameters
                ivf.search_preassigned_c(len(q), faiss.swig_ptr(q), k, faiss.swig_ptr(coarse_i),
                                         faiss.swig_ptr(coarse_d), faiss.swig_ptr(d_s), faiss.swig_ptr(i_s), False,
                                         params)  # fmt: skip
            finally:
                ivf.replace_invlists(self._empty, False)
            del shard
            dist, ids = _nearest(np.concatenate([dist, d_s], axis=1), np.concatenate([ids, i_s], axis=1), k)
        return dist, ids

    def close(self) -> None:
        self._codes.close()
        self._ids.close()


def _nearest(dist: np.ndarray, ids: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row the ``k`` smallest distances (a tie: the smaller id first; missing ids, -1, last)."""
    dist = np.where(ids < 0, np.inf, dist)
    tie = np.where(ids < 0, np.iinfo(np.int64).max, ids)
    order = np.lexsort((tie, dist), axis=1)[:, :k]
    return np.take_along_axis(dist, order, axis=1), np.take_along_axis(ids, order, axis=1)
