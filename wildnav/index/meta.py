"""The tile index's description (``index.json``), its settings, and the vectors it holds of each tile."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wildnav.errors import CacheMismatchError
from wildnav.features.base import Features
from wildnav.mapformat import INDEX_FILE, INDEX_META, MapFolder, TileRecord

INDEX_FORMAT = "wildnav-tile-index"
INDEX_VERSION = 1

FeatureLoader = Callable[[TileRecord], Features]


class StaleIndexError(CacheMismatchError):
    """The saved index does not describe the map's current caches (or is missing or unreadable)."""


@dataclass(frozen=True)
class IndexConfig:
    """How the index is built and searched (the build part is recorded in ``index.json``)."""

    max_per_tile: int = 1024  # strongest descriptors of each tile kept in the index
    # FAISS vector codec after the IVF coarse quantizer ("Flat", "SQ8", "SQ4", "PQ32", ...). SQ4: on 1,000 distinct
    # tiles it ranks real, winter and degraded views as SQ8 does (the same recall, the same 40 cold-start fixes)
    # in half the codes; the 1,000-tile flight 487 -> 434 MB; its search 105 -> 171 ms (bench/RESULTS.md "runtime").
    codec: str = "SQ4"
    nlist: int | None = None  # IVF lists; None: ~2 sqrt(N), at most N / 39
    flat_below: int = 4096  # fewer vectors than this: exact flat search, no training
    nprobe: int = 12  # lists visited per query
    neighbours: int = 8  # nearest neighbours per query descriptor
    max_queries: int = 1024  # strongest photo descriptors used to rank
    max_sq_dist: float = 0.8  # squared L2 between unit descriptors (cosine >= 0.6) to count a vote
    # an IVF index's lists wait in a temporary file and are read a shard at a time by each search
    # (wildnav.index.ondisk): the same neighbours, 62 MB less held on the 1,000-tile map, ~80 ms more a search.
    # The flight's choice (wildnav run --index-lists, disk by default); off where an index is only checked or built.
    lists_on_disk: bool = False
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


def faiss_module() -> Any:
    """The FAISS module (imported on first use: only building or searching an index needs it)."""
    import faiss  # lazy: an optional heavy backend, needed only when an index is built or searched

    return faiss


def index_factory_string(n: int, dim: int, cfg: IndexConfig) -> str:
    """The FAISS factory string for ``n`` vectors of ``dim``: exact below ``flat_below``, else IVF + the codec."""
    if n < cfg.flat_below:
        return "Flat"
    nlist = cfg.nlist or int(2 * math.sqrt(n))
    nlist = max(8, min(nlist, n // 39))
    return f"IVF{nlist},{cfg.codec}"


def strongest_rows(scores: np.ndarray, limit: int) -> np.ndarray:
    """Indices of the ``limit`` highest of ``scores`` (all when fewer), in partition order: the index's own
    selection (of each tile's vectors and of a photo's queries). The saved indexes hold their vectors in this order,
    so it is not :meth:`Features.strongest` (best first), which gives the same rows in another order."""
    n = len(scores)
    if n <= limit:
        return np.arange(n)
    return np.argpartition(-np.asarray(scores, np.float32), limit - 1)[:limit]


def index_vectors(scores: np.ndarray, descriptors: np.ndarray, max_per_tile: int) -> np.ndarray:
    """The rows of one tile's descriptors that its index holds: the strongest ``max_per_tile``, float32."""
    desc = np.asarray(descriptors, np.float32)
    return np.ascontiguousarray(desc[strongest_rows(scores, max_per_tile)])


def cache_stat(path: Path) -> tuple[int, int]:
    """(size, mtime in ns) of a cache file."""
    st = path.stat()
    return st.st_size, st.st_mtime_ns


def nlist_of(index: Any) -> int:
    """The number of inverted lists of an IVF index (1 for a flat one)."""
    faiss = faiss_module()
    ivf = faiss.try_extract_index_ivf(index)
    return int(ivf.nlist) if ivf is not None else 1
