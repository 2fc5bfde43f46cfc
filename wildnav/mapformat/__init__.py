"""The map format: the on-disk contract between ``tilegen`` (writer) and ``wildnav`` (reader).

Layout of a map folder (format ``wildnav-map`` version 1; every file name is in :mod:`~wildnav.mapformat.names`)::

    maps/NAME/
      map.json               manifest (MapManifest, with a TileRecord per tile)
      map.csv                original wildnav layout (CSV_COLUMNS)
      ATTRIBUTION.txt
      tiles/<tile-id>.tif    RGB GeoTIFF with an internal mask band (nodata is masked, never black)
      features/<conf>/<tile-id>.npz           feature caches (wildnav.features.cache)
      features/<conf>/index.json, index.faiss the tile index (wildnav.index)
      layers/<name>/         a refreshed imagery layer (format version 2, wildnav.mapformat.layers): a map
                             folder of the tiles a flight's photos covered, in the same grid

A flight bundle (``NAME.wnav``, :mod:`~wildnav.mapformat.bundle`) holds the same members in a checksummed ZIP.

Who writes what:

* ``tilegen build`` writes the tiles, ``map.json``/``map.csv`` (:meth:`MapFolder.save`) and ``ATTRIBUTION.txt``;
  ``tilegen features``/``build`` the caches and ``tilegen index`` the index (through the writers of
  :mod:`wildnav.features.cache` and :mod:`wildnav.index`, which ``wildnav`` also uses when it rebuilds a stale
  index); ``tilegen pack`` the bundle.
* ``wildnav`` only reads: :func:`open_map` gives a :class:`MapFolder` (or a :class:`BundleFolder`, read in place),
  whose manifest and tiles answer the map's geography (CRS, footprints, corners, which tiles meet a disc).
"""

from wildnav.mapformat.access import load_map, open_map
from wildnav.mapformat.bundle import (
    FIXED_MTIME,
    FIXED_MTIME_NS,
    TILE_MODES,
    BundleFolder,
    BundleInfo,
    BundleProblem,
    is_bundle_file,
    parse_sums,
    sums_text,
    truncation_report,
)
from wildnav.mapformat.folder import MapFolder, sha256_file
from wildnav.mapformat.imagery import (
    imagery_kind,
    no_imagery_message,
    preview_path,
    read_tile_rgb,
    require_full_imagery,
)
from wildnav.mapformat.layers import (
    BASE_LAYER,
    LAYER_SEP,
    LayerFolder,
    LayerRecord,
    check_layer_name,
    freshest_layer,
    layer_records,
    layer_tile,
    layered_id,
    open_layers,
    split_layered_id,
)
from wildnav.mapformat.manifest import MapManifest, TileRecord, map_csv_text, settings_hash, tile_id
from wildnav.mapformat.names import (
    ATTRIBUTION_NAME,
    BUNDLE_FORMAT,
    BUNDLE_MANIFEST,
    BUNDLE_SUFFIX,
    BUNDLE_VERSION,
    CACHE_SUFFIX,
    CORNER_NAMES,
    CSV_COLUMNS,
    CSV_NAME,
    FEATURES_DIR,
    INDEX_FILE,
    INDEX_LISTS,
    INDEX_META,
    INDEX_TRAINED,
    LAYERED_FORMAT_VERSION,
    LAYERS_DIR,
    MANIFEST_NAME,
    MAP_FORMAT,
    MAP_FORMAT_VERSION,
    PREVIEWS_DIR,
    READABLE_FORMAT_VERSIONS,
    SUMS_NAME,
    TILES_DIR,
)

__all__ = [
    "ATTRIBUTION_NAME", "BASE_LAYER", "BUNDLE_FORMAT", "BUNDLE_MANIFEST", "BUNDLE_SUFFIX", "BUNDLE_VERSION",
    "CACHE_SUFFIX", "CORNER_NAMES", "CSV_COLUMNS", "CSV_NAME", "FEATURES_DIR", "FIXED_MTIME", "FIXED_MTIME_NS",
    "INDEX_FILE", "INDEX_LISTS", "INDEX_META", "INDEX_TRAINED", "LAYERED_FORMAT_VERSION", "LAYERS_DIR", "LAYER_SEP",
    "MANIFEST_NAME", "MAP_FORMAT", "MAP_FORMAT_VERSION", "PREVIEWS_DIR", "READABLE_FORMAT_VERSIONS", "SUMS_NAME",
    "TILES_DIR", "TILE_MODES", "BundleFolder", "BundleInfo", "BundleProblem", "LayerFolder", "LayerRecord",
    "MapFolder", "MapManifest", "TileRecord", "check_layer_name", "freshest_layer", "imagery_kind",
    "is_bundle_file", "layer_records", "layer_tile", "layered_id", "load_map", "map_csv_text", "no_imagery_message",
    "open_layers", "open_map", "parse_sums", "preview_path", "read_tile_rgb", "require_full_imagery",
    "settings_hash", "sha256_file", "split_layered_id", "sums_text", "tile_id", "truncation_report",
]  # fmt: skip
