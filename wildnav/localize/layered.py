"""A refreshed map (format version 2) as the localizer sees it: the original tiles and every layer's tiles side by
side, one candidate each (:mod:`wildnav.mapformat.layers`).

A layer's tile ``r0001_c0002`` is the candidate ``r0001_c0002@<layer>``: the same footprint and pixel grid as the
original, with the features of the layer's imagery. Ranking and verification treat it as any other tile, so the
best of the two (or more) wins; the result names the grid tile and the layer apart
(:func:`wildnav.mapformat.split_layered_id`, the ``layer`` column of ``results.csv``).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Collection, Iterator, Mapping
from typing import Any

from wildnav.errors import MapFormatError
from wildnav.features.base import Features
from wildnav.features.tilestore import LazyTileFeatures, load_tile_features
from wildnav.index import StaleIndexError, TileIndex
from wildnav.mapformat import LAYER_SEP, MapFolder, MapManifest, layer_tile, layered_id, open_layers, split_layered_id

log = logging.getLogger(__name__)


@dataclasses.dataclass
class LayerView:
    """One layer's part of the localizer: its name, its tiles' features (by grid id) and its index, if any."""

    name: str
    features: Mapping[str, Features]
    index: TileIndex | None = None


class LayeredFeatures(Mapping[str, Features]):
    """Tile features by localizer id: the original tiles' under their own ids, each layer's as ``<id>@<layer>``."""

    def __init__(self, base: Mapping[str, Features], layers: list[LayerView]) -> None:
        self.base, self.layers = base, {v.name: v for v in layers}

    def __getitem__(self, tid: str) -> Features:
        tile, layer = split_layered_id(tid)
        if layer in self.layers:
            return self.layers[layer].features[tile]
        if tile != tid:
            raise KeyError(tid)
        return self.base[tid]

    def __contains__(self, tid: object) -> bool:
        if not isinstance(tid, str):
            return False
        tile, layer = split_layered_id(tid)
        return tile in self.layers[layer].features if layer in self.layers else tile == tid and tid in self.base

    def __iter__(self) -> Iterator[str]:
        yield from self.base
        for v in self.layers.values():
            for tid in v.features:
                yield layered_id(tid, v.name)

    def __len__(self) -> int:
        return len(self.base) + sum(len(v.features) for v in self.layers.values())


class LayeredIndex:
    """The map's tile index with its layers' (``TileIndex``'s ``__len__``/``rank``/``meta``): a shortlisted original
    tile brings its layer twins, and each layer's own index adds the layer tiles it ranks."""

    def __init__(self, base: TileIndex, layers: list[LayerView]) -> None:
        self.base, self.layers = base, layers
        self.meta = base.meta

    def __len__(self) -> int:
        return len(self.base) + sum(len(v.features) for v in self.layers)

    def rank(self, features: Features, top_k: int = 10, allowed: Collection[str] | None = None
             ) -> list[tuple[str, float]]:
        grid = None if allowed is None else {split_layered_id(t)[0] for t in allowed}
        ok = (lambda t: True) if allowed is None else set(allowed).__contains__
        out: dict[str, float] = {}
        for tid, s in self.base.rank(features, top_k=top_k, allowed=grid):
            for cand in [tid, *(layered_id(tid, v.name) for v in self.layers if tid in v.features)]:
                if ok(cand):
                    out[cand] = max(out.get(cand, 0.0), s)
        for v in self.layers:
            if v.index is None:
                continue
            for tid, s in v.index.rank(features, top_k=top_k, allowed=grid):
                cand = layered_id(tid, v.name)
                if ok(cand):
                    out[cand] = max(out.get(cand, 0.0), s)
        return sorted(out.items(), key=lambda kv: -kv[1])


def with_layers(
    folder: MapFolder,
    manifest: MapManifest,
    ext: Any,
    features: Mapping[str, Features],
    index: TileIndex | None,
    *,
    lazy: bool,
) -> tuple[MapManifest, Mapping[str, Features], Any, str]:
    """The manifest, features and index of the localizer over the map and its layers (unchanged without layers),
    and a note naming the layers used. A layer without ``ext``'s caches is left out with a log line."""
    if not manifest.layers:
        return manifest, features, index, ""
    views: list[LayerView] = []
    extra_tiles = []
    for rec, lf, lm in open_layers(folder, manifest):
        have = [t for t in lm.tiles if lf.is_file(lf.cache_path(ext.name, t.id))]
        if not have:
            log.info("layer %s has no %s caches: not matched", rec.name, ext.name)
            continue
        lm = dataclasses.replace(lm, tiles=have)
        try:
            feats: Mapping[str, Features] = (LazyTileFeatures(lf, lm, ext) if lazy
                                             else load_tile_features(lf, lm, ext))  # fmt: skip
        except MapFormatError as exc:
            raise MapFormatError(f"layer {rec.name} of map {folder.root}: {exc}") from exc
        lindex = None
        if index is not None:
            try:
                lindex = TileIndex.load(lf, lm, ext.name, ext.config_hash, config=index.config)
            except StaleIndexError as exc:
                log.info("layer %s: no usable %s tile index (%s); its tiles come with their originals", rec.name,
                         ext.name, exc)
        views.append(LayerView(rec.name, feats, lindex))
        extra_tiles += [layer_tile(t, rec.name) for t in have]
    if not views:
        return manifest, features, index, ""
    combined = dataclasses.replace(manifest, tiles=[*manifest.tiles, *extra_tiles])
    return (combined, LayeredFeatures(features, views),
            LayeredIndex(index, views) if index is not None else None, layers_note(combined))  # fmt: skip


def layers_note(manifest: MapManifest) -> str:
    """``"; layers NAME (N tiles), ..."`` for the layer tiles a localizer's manifest holds ("" for none)."""
    counts: dict[str, int] = {}
    for t in manifest.tiles:
        _, layer = split_layered_id(t.id)
        if t.id != layer and LAYER_SEP in t.id:
            counts[layer] = counts.get(layer, 0) + 1
    return "; layers " + ", ".join(f"{k} ({v} tiles)" for k, v in counts.items()) if counts else ""
