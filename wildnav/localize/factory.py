"""The one place a localizer is assembled: extractor(s), pyramid levels, ranking (tile index or exhaustive), and
the fallback chain, from one configuration.

:func:`build_localizer` is what ``wildnav run``, the demo and the benchmarks call; :func:`single_localizer` builds
the localizer of one cache level (what the others are made of). The retrieval module (:mod:`wildnav.index`) and the
stages only provide parts.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from wildnav.errors import InvalidInputError, MapFormatError
from wildnav.features.base import Features
from wildnav.features.loading import get_extractor
from wildnav.features.onnx_models import map_onnx_dir
from wildnav.features.pyramid import level_names
from wildnav.features.tilestore import LazyTileFeatures, load_tile_features
from wildnav.index import IndexConfig, StaleIndexError, TileIndex, rebuild_index
from wildnav.localize.base import PhotoLocalizer
from wildnav.localize.config import LocalizerConfig
from wildnav.localize.fallback import SEPARATOR, FallbackLocalizer
from wildnav.localize.layered import layers_note, with_layers
from wildnav.localize.levels import LevelledLocalizer
from wildnav.localize.localizer import Localizer
from wildnav.mapformat import MapFolder, MapManifest, open_map

log = logging.getLogger(__name__)

INDEX_LIST_PLACES = ("disk", "memory")  # where a flight's tile index keeps its lists between searches (--index-lists)
DEFAULT_INDEX_LISTS = "disk"
AUTO_INDEX_MIN_TILES = 64  # with --index left to auto, smaller maps without an index rank exhaustively quietly

#: Working sizes (tile widths) a photo of unknown footprint is tried at on a coarser pyramid level: together with
#: the base level's (0.35, 0.7) they cover footprints of ~0.3 to 1.5 tile widths (docs "wildnav run").
COARSE_UNKNOWN_SCALE_FRACTIONS = (1.0, 1.5)


def load_extractor(name: str, device: str = "cpu", runtime: str = "torch", onnx_dir: str | Path | None = None) -> Any:
    """The shared extractor from :mod:`wildnav.features` (loaded once per process) on ``runtime`` (torch, onnx or
    auto: :func:`wildnav.features.runtime.resolve_runtime`)."""
    return get_extractor(name, device=device, runtime=runtime, onnx_dir=onnx_dir)


def build_localizer(
    map_dir: str | Path,
    extractor: str | Any = "aliked",
    device: str = "cpu",
    use_index: bool | None = None,
    *,
    levels: bool | Sequence[str] = True,
    runtime: str = "torch",
    onnx_dir: str | Path | None = None,
    index_lists: str = DEFAULT_INDEX_LISTS,
    **conf: Any,
) -> tuple[PhotoLocalizer, str]:
    """The localizer ``wildnav run`` uses on ``map_dir`` (a map folder or a ``.wnav`` bundle), and a one-line note
    on the ranking used.

    ``use_index``: True: rank the cold start through the map's tile index, building it first when missing or stale;
    None (auto): use it when a fresh one is saved, else rank exhaustively; False: rank exhaustively. With the index,
    tile caches are read lazily (bounded memory). Where the map holds other pyramid levels of the extractor (and
    ``levels``: True, or a list naming some of them), the result is a :class:`LevelledLocalizer` over them.
    ``extractor`` ``"aliked+disk"`` names a combination (:class:`FallbackLocalizer`: a photo the first cannot fix
    goes to the next). ``runtime`` / ``onnx_dir``: where the learned models run (:func:`load_extractor`); without
    ``onnx_dir``, the ONNX models the map carries (:func:`~wildnav.features.onnx_models.map_onnx_dir`), else the
    user's; the note names the runtime each extractor got. ``index_lists``: where the tile index's lists wait between
    searches, ``disk`` (:mod:`wildnav.index.ondisk`) or ``memory``. ``conf``: flat options of :class:`LocalizerConfig`.
    """
    index_config = index_config_for(index_lists)
    if isinstance(extractor, str) and SEPARATOR in extractor:
        names = [n.strip() for n in extractor.split(SEPARATOR) if n.strip()]
        if len(names) < 2:
            raise InvalidInputError(f"--extractor {extractor!r}: name two extractors or more, e.g. aliked+disk")
        built = [build_localizer(map_dir, n, device, use_index, levels=levels, runtime=runtime, onnx_dir=onnx_dir,
                                 index_lists=index_lists, **conf) for n in names]  # fmt: skip
        notes = "; ".join(f"{n}: {note}" for n, (_, note) in zip(names, built, strict=True))
        return (FallbackLocalizer([loc for loc, _ in built], names),
                f"extractors {', then '.join(names)} (the next one on a no_fix); {notes}")

    folder = open_map(map_dir)
    manifest = folder.load()
    if onnx_dir is None and runtime != "torch":  # the models a bundle carries (tilegen pack) before the user cache
        onnx_dir = map_onnx_dir(folder)
    ext = load_extractor(extractor, device, runtime, onnx_dir) if isinstance(extractor, str) else extractor
    loc, note = level_localizer(folder, manifest, ext, use_index, conf, index_config=index_config)
    note = f"{note}; runtime {runtime_of(ext)}"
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
        level_ext = load_extractor(name, device, runtime, onnx_dir)
        out.append(level_localizer(folder, manifest, level_ext, use_index, level_conf, photo_extractor=ext,
                                   index_config=index_config)[0])  # fmt: skip
    return LevelledLocalizer(out), f"{note}; pyramid levels {', '.join(names)}"


def index_config_for(index_lists: str) -> IndexConfig:
    """The tile index's search settings for ``--index-lists`` (disk or memory); one clear error for another name."""
    if index_lists not in INDEX_LIST_PLACES:
        raise InvalidInputError(f"--index-lists {index_lists!r}: name one of {', '.join(INDEX_LIST_PLACES)}")
    return IndexConfig(lists_on_disk=index_lists == "disk")


def runtime_of(ext: Any) -> str:
    """The runtime of an extractor's models: ``onnx`` (ONNX Runtime) or ``torch``."""
    return str(getattr(ext, "runtime", "torch"))


def level_localizer(
    folder: MapFolder,
    manifest: MapManifest,
    ext: Any,
    use_index: bool | None,
    conf: dict[str, Any],
    photo_extractor: Any = None,
    index_config: IndexConfig | None = None,
) -> tuple[Localizer, str]:
    """One cache level's localizer and its ranking note (see :func:`build_localizer`); ``index_config``: the tile
    index's search settings (default: the flight's, :data:`DEFAULT_INDEX_LISTS`)."""
    index_config = index_config or index_config_for(DEFAULT_INDEX_LISTS)
    if use_index is False:
        exhaustive = _assemble(folder, manifest, ext, conf, photo_extractor=photo_extractor)
        return exhaustive, "ranking: exhaustive (--no-index)" + layers_note(exhaustive.manifest)
    try:
        index = TileIndex.load(folder, manifest, ext.name, ext.config_hash, config=index_config)
        note = f"ranking: tile index ({len(index)} tiles, {index.meta.total} vectors, {index.meta.factory})"
    except StaleIndexError as exc:
        if use_index is None:
            if len(manifest.tiles) >= AUTO_INDEX_MIN_TILES:
                log.warning("%s; ranking every tile instead (slower on a large map)", exc)
            loc = _assemble(folder, manifest, ext, conf, photo_extractor=photo_extractor)
            return loc, f"ranking: exhaustive (no usable tile index: {exc})" + layers_note(loc.manifest)
        index = rebuild_index(folder, manifest, ext.name, ext.config_hash, exc, config=index_config)
        note = f"ranking: tile index, rebuilt ({len(index)} tiles, {index.meta.total} vectors)"
    lazy: Mapping[str, Features] = LazyTileFeatures(folder, manifest, ext)
    manifest, lazy, index, lnote = with_layers(folder, manifest, ext, lazy, index, lazy=True)
    return _assemble(folder, manifest, ext, conf, tile_features=lazy, index=index,
                     photo_extractor=photo_extractor), note + lnote  # fmt: skip


def single_localizer(
    map_dir: str | Path,
    extractor: str | Any = "aliked",
    device: str = "cpu",
    *,
    tile_features: Mapping[str, Features] | None = None,
    photo_extractor: Any = None,
    **conf: Any,
) -> Localizer:
    """The localizer of one cache level of ``map_dir`` with exhaustive ranking (every cache loaded, or the given
    ``tile_features``); ``conf``: flat options of :class:`LocalizerConfig` (or ``config=`` one)."""
    folder = open_map(map_dir)
    manifest = folder.load()
    if not manifest.tiles:
        raise MapFormatError(f"map {map_dir} has no tiles")
    config: LocalizerConfig = conf.pop("config", None) or LocalizerConfig.from_kwargs(**conf)
    ext = load_extractor(extractor, device) if isinstance(extractor, str) else extractor
    return _assemble(folder, manifest, ext, {"config": config}, tile_features=tile_features,
                     photo_extractor=photo_extractor)  # fmt: skip


def _assemble(
    folder: MapFolder,
    manifest: MapManifest,
    ext: Any,
    conf: dict[str, Any],
    *,
    tile_features: Mapping[str, Features] | None = None,
    index: TileIndex | None = None,
    photo_extractor: Any = None,
) -> Localizer:
    """Read the caches (unless given), build the localizer, warm it up: the one place a Localizer is made."""
    conf = dict(conf)
    if not manifest.tiles:
        raise MapFormatError(f"map {folder.root} has no tiles")
    config: LocalizerConfig = conf.pop("config", None) or LocalizerConfig.from_kwargs(**conf)
    t0 = time.perf_counter()
    given = tile_features is not None
    feats = tile_features
    if feats is None:  # every cache read, the refreshed layers' too (wildnav.localize.layered)
        feats = load_tile_features(folder, manifest, ext)
        manifest, feats, index, _ = with_layers(folder, manifest, ext, feats, index, lazy=False)
    loc = Localizer(folder, manifest, ext, feats, config, index=index, photo_extractor=photo_extractor)
    if not given:  # every cache read: the dense ranking stack now, not on the first photo
        _ = loc.ranker.index
    loc.load_time_s = time.perf_counter() - t0
    # torch picks and allocates kernels on its first calls (seconds): warmed up now, not on the first photo. ONNX
    # Runtime and OpenVINO prepare at session creation, and their first photo costs what a later one does, so a
    # warm-up would only delay the first fix (bench/RESULTS.md "runtime": 0.2-0.5 s of it on a 36-tile map)
    if config.warm_up and runtime_of(ext) == "torch":
        loc.warm_up()
    log.info("map %s: %d tiles, caches loaded in %.2f s", folder.root, len(loc.tiles), loc.load_time_s)
    return loc
