"""A map's tile features for the localizer: every cache read at once, or read on first use in a bounded LRU."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Mapping
from typing import Any

from wildnav.errors import MapFormatError
from wildnav.features.base import Features
from wildnav.features.cache import decode_features, load_map_features, read_tile_features, recompute_hint
from wildnav.mapformat import MapFolder, MapManifest


def load_tile_features(folder: MapFolder, manifest: MapManifest, extractor: Any) -> dict[str, Features]:
    """All tiles' cached features (validated); a missing cache set is one clear error naming the fix."""
    if not folder.is_dir(folder.features_dir(extractor.name)):
        raise MapFormatError(
            f"map {folder.root} has no feature caches for extractor {extractor.name!r}; compute them with "
            f"{recompute_hint(folder, extractor.name, overwrite=False)}"
        )
    return load_map_features(folder, manifest, extractor)


class LazyTileFeatures(Mapping[str, Features]):
    """Tile id -> validated cached features, read on first use and kept in a bounded LRU (flight-time memory).

    The LRU keeps the descriptors as the cache stores them (int8 by default: a quarter of float32) and decodes
    them on each access (about 0.7 ms for a tile's; a flight on its track reads one tile a photo)."""

    def __init__(self, folder: MapFolder, manifest: MapManifest, extractor: Any, cache_tiles: int = 64) -> None:
        self.folder, self.extractor, self.cache_tiles = folder, extractor, cache_tiles
        self._tiles = {t.id: t for t in manifest.tiles}
        self._lru: OrderedDict[str, Features] = OrderedDict()
        self.reads = 0

    def __getitem__(self, tid: str) -> Features:
        f = self._lru.get(tid)
        if f is not None:
            self._lru.move_to_end(tid)
            return decode_features(f)
        f = read_tile_features(self.folder, self._tiles[tid], self.extractor, decode=False)
        self.reads += 1
        self._lru[tid] = f
        if len(self._lru) > self.cache_tiles:
            self._lru.popitem(last=False)
        return decode_features(f)

    def __contains__(self, tid: object) -> bool:
        return tid in self._tiles

    def __iter__(self) -> Iterator[str]:
        return iter(self._tiles)

    def __len__(self) -> int:
        return len(self._tiles)
