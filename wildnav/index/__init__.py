"""The global tile index: FAISS over every tile's strongest cached descriptors, for the cold start on a large map.

:mod:`~wildnav.index.tileindex` builds, checks, loads and searches it; :mod:`~wildnav.index.meta` describes it
(``index.json``); :mod:`~wildnav.index.compact` is its form without codes in a flight bundle. The index ranks
tiles; it assembles no localizer (:mod:`wildnav.localize.factory` puts it in front of the exact ranking).
"""

from wildnav.index.compact import (
    cached_index_vectors,
    index_sha256,
    join_index,
    load_compact,
    rejoin_index,
    split_index,
)
from wildnav.index.meta import (
    INDEX_FORMAT,
    INDEX_VERSION,
    FeatureLoader,
    IndexConfig,
    IndexedTile,
    IndexMeta,
    StaleIndexError,
    index_paths,
    index_vectors,
    strongest_rows,
)
from wildnav.index.tileindex import (
    TileIndex,
    build_index,
    check_index,
    default_loader,
    features_loader_from,
    load_or_build,
    rebuild_index,
    set_threads,
)
from wildnav.mapformat import INDEX_FILE, INDEX_LISTS, INDEX_META, INDEX_TRAINED

__all__ = [
    "INDEX_FILE", "INDEX_FORMAT", "INDEX_LISTS", "INDEX_META", "INDEX_TRAINED", "INDEX_VERSION", "FeatureLoader",
    "IndexConfig", "IndexMeta", "IndexedTile", "StaleIndexError", "TileIndex", "build_index", "cached_index_vectors",
    "check_index", "default_loader", "features_loader_from", "index_paths", "index_sha256", "index_vectors",
    "join_index", "load_compact", "load_or_build", "rebuild_index", "rejoin_index", "set_threads", "split_index",
    "strongest_rows",
]  # fmt: skip
