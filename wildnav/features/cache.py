"""Per-tile feature caches: ``features/<conf>/<tile-id>.npz``, written atomically, validated on every read.

Each ``.npz`` holds ``keypoints`` (N, 2) float32 (original tile pixels, corner-origin), ``scores`` (N,) float32,
``descriptors`` in the configuration's ``descriptor_dtype`` ((N, D) int8, float16 or float32, or int4 packed as
(N, D/2) uint8: the array's dtype says which, see :mod:`wildnav.features.precision`), ``image_size`` (2,) int32
``(w, h)`` and ``metadata``: a JSON string with the extractor name, its full configuration, the configuration
hash, the weight file sha256, the wildnav version and the tile's sha256. Caches are data: they load with
``allow_pickle=False``.

A cache that differs from its configuration only by a higher descriptor precision (a float16 or int8 cache of an
int4 configuration: caches made before int4 became the default) is *convertible*: :func:`convert_tile_cache`
re-encodes its stored descriptors, which gives the bytes a new extraction would (no model run).
"""

from __future__ import annotations

import io
import json
import logging
import zipfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from wildnav import __version__
from wildnav.atomic import atomic_open
from wildnav.errors import CacheCorruptError, CacheMismatchError, ImageReadError
from wildnav.features.base import Features
from wildnav.features.precision import PRECISION_RANK, decode_descriptors, encode_descriptors, stored_precision
from wildnav.features.registry import CACHE_FORMAT_VERSION, CONFS, config_hash, resolve_conf
from wildnav.features.weights import find_weights, weights_key_for, weights_sha256
from wildnav.mapformat import MapFolder, MapManifest, TileRecord

log = logging.getLogger(__name__)

ARRAY_KEYS = ("keypoints", "scores", "descriptors", "image_size", "metadata")


class CacheMissingError(CacheMismatchError):
    """A tile has no feature cache for the requested configuration."""


class CacheConvertibleError(CacheMismatchError):
    """A cache of the right configuration but for a higher descriptor precision: :func:`convert_tile_cache`."""


@dataclass(frozen=True)
class CacheProblem:
    """One fault found by :func:`verify_caches`."""

    conf: str
    tile: str
    kind: str  # missing | corrupt | mismatch | orphan
    message: str

    def __str__(self) -> str:
        return f"{self.conf}/{self.tile}: {self.kind}: {self.message}"


def convertible_from(meta: dict[str, Any], conf: dict[str, Any]) -> str | None:
    """The stored precision of a cache (``meta``) that ``conf`` can convert without extracting again: same
    configuration but ``descriptor_dtype``, stored at a higher precision. None when it is not that case."""
    stored = meta.get("conf")
    if not isinstance(stored, dict) or config_hash(stored) != meta.get("config_hash"):
        return None
    src, dst = stored.get("descriptor_dtype"), conf.get("descriptor_dtype")
    if src not in PRECISION_RANK or dst not in PRECISION_RANK or PRECISION_RANK[src] <= PRECISION_RANK[dst]:
        return None
    rest = ("descriptor_dtype", "matcher")
    same = {k: v for k, v in stored.items() if k not in rest} == {k: v for k, v in conf.items() if k not in rest}
    return str(src) if same else None


def _on_map(folder: MapFolder, command: str) -> str:
    """``command`` (a ``tilegen features`` call) for ``folder``; a bundle is read-only: run it on the map folder the
    bundle was packed from, then pack again."""
    if folder.read_only:
        return (f"`{command.format(map='maps/NAME')}` on the map folder {folder.root.name} was packed from, then "
                f"`tilegen pack` it again (a bundle is read-only)")
    return f"`{command.format(map=folder.root)}`"


def convert_hint(folder: MapFolder, conf_name: str) -> str:
    """The command that converts a map's caches to ``conf_name``'s descriptor precision (no re-extraction)."""
    return _on_map(folder, f"tilegen features --map {{map}} --extractor {conf_name}")


def recompute_hint(folder: MapFolder, conf_name: str, overwrite: bool = True) -> str:
    """The command that recomputes a map's caches for ``conf_name``."""
    flag = " --overwrite" if overwrite else ""
    return _on_map(folder, f"tilegen features --map {{map}} --extractor {conf_name}{flag}")


def read_tile_image(folder: MapFolder, tile: TileRecord) -> tuple[np.ndarray, np.ndarray]:
    """A tile GeoTIFF as (HxWx3 uint8 RGB, HxW bool valid mask); unreadable -> :class:`ImageReadError`."""
    import rasterio

    path = folder.tile_path(tile)
    try:
        with rasterio.open(path) as ds:
            if ds.count < 3:
                raise ImageReadError(f"tile {path} has {ds.count} band(s), expected RGB")
            rgb = ds.read([1, 2, 3])
            valid = ds.dataset_mask() > 0
    except rasterio.RasterioIOError as exc:
        raise ImageReadError(f"cannot read tile {path}: {exc}") from exc
    if rgb.dtype != np.uint8:
        hi = float(np.nanmax(rgb)) if rgb.size else 1.0
        rgb = np.clip(rgb.astype(np.float64) * (255.0 / max(hi, 1e-9)), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(np.transpose(rgb, (1, 2, 0))), valid


def read_tile_mask(folder: MapFolder, tile: TileRecord) -> np.ndarray:
    """A tile GeoTIFF's valid-pixel mask (HxW bool)."""
    import rasterio

    path = folder.tile_path(tile)
    try:
        with rasterio.open(path) as ds:
            return ds.dataset_mask() > 0
    except rasterio.RasterioIOError as exc:
        raise ImageReadError(f"cannot read tile {path}: {exc}") from exc


def cache_metadata(extractor: Any, tile: TileRecord, n: int) -> dict[str, Any]:
    """The metadata entry stored with a cache."""
    return {
        "cache_format": CACHE_FORMAT_VERSION,
        "extractor": extractor.name,
        "conf": extractor.conf,
        "config_hash": extractor.config_hash,
        "weights_sha256": extractor.weights_sha256,
        "wildnav_version": __version__,
        "tile_id": tile.id,
        "tile_sha256": tile.sha256,
        "num_keypoints": int(n),
        "created": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def save_features(path: Path, features: Features, metadata: dict[str, Any], descriptor_dtype: str) -> Path:
    """Write one cache file atomically."""
    arrays = {
        "keypoints": np.ascontiguousarray(features.keypoints, np.float32).reshape(-1, 2),
        "scores": np.ascontiguousarray(features.scores, np.float32).reshape(-1),
        "descriptors": encode_descriptors(features.descriptors, descriptor_dtype),
        "image_size": np.asarray(features.image_size, np.int32).reshape(2),
        "metadata": np.array(json.dumps(metadata, sort_keys=True)),
    }
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def _read_npz(path: Path, folder: MapFolder | None, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The arrays ``keys`` of one cache file (read through ``folder`` when given); a missing file raises
    :class:`FileNotFoundError`, any other fault a :class:`CacheCorruptError`."""
    try:
        source: Any = path if folder is None else io.BytesIO(folder.read_bytes(path))
        with np.load(source, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise CacheCorruptError(f"feature cache {path} lacks {', '.join(missing)}")
            return {k: z[k] for k in keys}
    except (CacheCorruptError, FileNotFoundError):
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise CacheCorruptError(f"feature cache {path} is unreadable ({exc.__class__.__name__}: {exc})") from exc


def read_cache_arrays(path: Path, folder: MapFolder | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """One cache file's arrays as stored (descriptors int4, int8, float16 or float32) and its metadata, checked for
    structure; any fault is a :class:`CacheCorruptError`.

    ``folder``: read ``path`` through that map's member access (a bundle read in place); default the file system.
    """
    data = _read_npz(path, folder, ARRAY_KEYS)
    try:
        meta = json.loads(str(data["metadata"]))
    except ValueError as exc:  # json.JSONDecodeError included
        raise CacheCorruptError(f"feature cache {path} is unreadable ({exc.__class__.__name__}: {exc})") from exc
    kps, scores, desc, size = data["keypoints"], data["scores"], data["descriptors"], data["image_size"]
    stored = stored_precision(desc)
    n = kps.shape[0] if kps.ndim == 2 else -1
    if (
        not isinstance(meta, dict)
        or kps.ndim != 2
        or kps.shape[1] != 2
        or kps.dtype != np.float32
        or scores.shape != (n,)
        or desc.ndim != 2
        or desc.shape[0] != n
        or stored is None
        or size.shape != (2,)
        or meta.get("num_keypoints", n) != n
    ):
        raise CacheCorruptError(f"feature cache {path} has inconsistent arrays")
    conf = meta.get("conf")
    declared = conf.get("descriptor_dtype") if isinstance(conf, dict) else None
    if declared is not None and declared != stored:
        raise CacheCorruptError(f"feature cache {path} stores {stored} descriptors where its configuration says "
                                f"{declared}")
    return data, meta


def read_scored_descriptors(path: Path, folder: MapFolder | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A cache file's scores (float32) and descriptors (decoded as :func:`load_cache_file` decodes them), its
    other arrays left unread (what a bundle's tile index is re-encoded from); any fault is a
    :class:`CacheCorruptError`."""
    data = _read_npz(path, folder, ("scores", "descriptors"))
    scores, desc = data["scores"], data["descriptors"]
    if desc.ndim != 2 or scores.shape != (desc.shape[0],) or stored_precision(desc) is None:
        raise CacheCorruptError(f"feature cache {path} has inconsistent arrays")
    return scores.astype(np.float32), decode_descriptors(desc)


def load_cache_file(path: Path, folder: MapFolder | None = None, *, decode: bool = True
                    ) -> tuple[Features, dict[str, Any]]:
    """Read and structurally check one cache file (descriptors decoded to float32; ``decode`` False: as stored,
    for :func:`decode_features`); any fault is a :class:`CacheCorruptError`.

    ``folder``: read ``path`` through that map's member access (a bundle read in place); default the file system.
    """
    data, meta = read_cache_arrays(path, folder)
    size = data["image_size"]
    desc = decode_descriptors(data["descriptors"]) if decode else data["descriptors"]
    feats = Features(data["keypoints"], data["scores"].astype(np.float32), desc, (int(size[0]), int(size[1])))
    return feats, meta


def decode_features(stored: Features) -> Features:
    """Features read with ``decode=False``, their descriptors decoded to float32 (as a decoding read gives them)."""
    return Features(stored.keypoints, stored.scores, decode_descriptors(stored.descriptors), stored.image_size)


def descriptor_width(stored: np.ndarray) -> int:
    """The descriptor dimension of a stored descriptor array (int4 packs two values a byte)."""
    return int(stored.shape[1]) * (2 if stored.dtype == np.uint8 else 1)


def _check_identity(
    path: Path, meta: dict[str, Any], tile: TileRecord, chash: str, wsha: str | None, hint: str
) -> None:
    if meta.get("config_hash") != chash:
        raise CacheMismatchError(
            f"feature cache {path} was made with another configuration (hash {meta.get('config_hash')}, "
            f"expected {chash}); recompute it with {hint}"
        )
    if wsha is not None and meta.get("weights_sha256") != wsha:
        raise CacheMismatchError(
            f"feature cache {path} was made with other weights (sha256 {str(meta.get('weights_sha256'))[:12]}, "
            f"expected {wsha[:12]}); recompute it with {hint}"
        )
    if meta.get("tile_sha256") != tile.sha256:
        raise CacheMismatchError(
            f"feature cache {path} belongs to another version of tile {tile.id} (tile checksum differs); "
            f"recompute it with {hint}"
        )


def write_tile_features(
    folder: MapFolder,
    tile: TileRecord,
    extractor: Any,
    image: np.ndarray | None = None,
    *,
    mask: np.ndarray | None = None,
) -> Path:
    """Extract ``tile``'s features (reading its GeoTIFF unless ``image`` is given) and cache them atomically.

    Keypoints in masked (nodata) pixels are dropped. Sets ``tile.keypoints[extractor.name]``.
    Raises :class:`ImageReadError` when the tile cannot be read.
    """
    if image is None:
        image, file_mask = read_tile_image(folder, tile)
        mask = file_mask if mask is None else mask
    elif mask is None and tile.valid_fraction < 1.0 and folder.tile_path(tile).is_file():
        mask = read_tile_mask(folder, tile)
    if mask is not None and mask.all():
        mask = None
    feats = extractor.extract(image, mask=mask)
    path = folder.cache_path(extractor.name, tile.id)
    save_features(path, feats, cache_metadata(extractor, tile, len(feats)), extractor.conf["descriptor_dtype"])
    tile.keypoints[extractor.name] = len(feats)
    return path


def read_tile_features(folder: MapFolder, tile: TileRecord, extractor: Any, *, decode: bool = True) -> Features:
    """The validated cached features of ``tile`` for ``extractor`` (``decode`` False: descriptors as stored, for
    :func:`decode_features`).

    Raises :class:`CacheMissingError` (no file), :class:`CacheCorruptError` (unreadable) or
    :class:`CacheMismatchError` (other configuration, weights or tile), each naming the command that fixes it.
    """
    path = folder.cache_path(extractor.name, tile.id)
    try:
        feats, meta = load_cache_file(path, folder, decode=decode)
    except FileNotFoundError:
        raise CacheMissingError(
            f"tile {tile.id} has no {extractor.name} feature cache ({path}); compute it with "
            f"{recompute_hint(folder, extractor.name, overwrite=False)}"
        ) from None
    except CacheCorruptError as exc:
        raise CacheCorruptError(f"{exc}; recompute it with {recompute_hint(folder, extractor.name, False)}") from None
    hint = recompute_hint(folder, extractor.name)
    if meta.get("config_hash") != extractor.config_hash and (src := convertible_from(meta, extractor.conf)):
        _check_identity(path, meta, tile, str(meta["config_hash"]), extractor.weights_sha256, hint)
        raise CacheConvertibleError(
            f"feature cache {path} holds {src} descriptors where configuration {extractor.name} stores "
            f"{extractor.conf['descriptor_dtype']}; convert it (no re-extraction) with "
            f"{convert_hint(folder, extractor.name)}"
        )
    _check_identity(path, meta, tile, extractor.config_hash, extractor.weights_sha256, hint)
    if feats.image_size != (tile.width, tile.height):
        raise CacheMismatchError(f"feature cache {path} is for a {feats.image_size} image, tile is "
                                 f"{tile.width}x{tile.height}; recompute it with {hint}")
    if descriptor_width(feats.descriptors) != extractor.descriptor_dim:
        raise CacheCorruptError(f"feature cache {path} has {descriptor_width(feats.descriptors)}-D descriptors, "
                                f"expected {extractor.descriptor_dim}")
    return feats


def convert_tile_cache(folder: MapFolder, tile: TileRecord, extractor: Any) -> Path:
    """Re-encode a convertible cache of ``tile`` (see :func:`convertible_from`) at ``extractor``'s descriptor
    precision, atomically: the arrays a new extraction would write, without running the model.

    The metadata keeps its creation date and gains ``converted_from`` (the old precision) and ``converted``.
    Raises :class:`CacheMismatchError` when the cache is not convertible (other configuration, weights, tile).
    """
    path = folder.cache_path(extractor.name, tile.id)
    data, meta = read_cache_arrays(path, folder)
    src = convertible_from(meta, extractor.conf)
    hint = recompute_hint(folder, extractor.name)
    if src is None:
        raise CacheMismatchError(f"feature cache {path} cannot be converted to {extractor.name}'s configuration; "
                                 f"recompute it with {hint}")
    _check_identity(path, meta, tile, str(meta["config_hash"]), extractor.weights_sha256, hint)
    size = data["image_size"]
    feats = Features(data["keypoints"], data["scores"], decode_descriptors(data["descriptors"]),
                     (int(size[0]), int(size[1])))
    new_meta = {**meta, "cache_format": CACHE_FORMAT_VERSION, "conf": extractor.conf,
                "config_hash": extractor.config_hash, "wildnav_version": __version__, "converted_from": src,
                "converted": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
    save_features(path, feats, new_meta, extractor.conf["descriptor_dtype"])
    tile.keypoints[extractor.name] = len(feats)
    return path


def load_map_features(
    folder: MapFolder, manifest: MapManifest, extractor: Any, *, workers: int = 4
) -> dict[str, Features]:
    """Every tile's validated features for ``extractor`` (flight time: nothing is recomputed).

    Any missing, corrupt or mismatched cache raises (the first one found, with the command that fixes it).
    """
    tiles = list(manifest.tiles)
    if not tiles:
        return {}
    with ThreadPoolExecutor(max_workers=max(1, min(workers, len(tiles)))) as pool:
        feats = list(pool.map(lambda t: read_tile_features(folder, t, extractor), tiles))
    return {t.id: f for t, f in zip(tiles, feats, strict=True)}


def expected_identity(conf_name: str) -> tuple[str, str | None] | None:
    """(config hash, weights sha256 or None when unknown here) of the registry's ``conf_name``, or None."""
    if conf_name not in CONFS:
        return None
    conf = resolve_conf(conf_name)
    wsha: str | None = None
    try:

        key = weights_key_for(conf)
        if key is None:
            wsha = ""
        elif key is not None and (p := find_weights(key)) is not None and p.is_file():
            wsha = weights_sha256(p)
    except OSError:
        wsha = None
    return config_hash(conf), wsha


def cache_status(folder: MapFolder, tile: TileRecord, extractor: Any) -> str:
    """``ok``, ``missing``, ``corrupt``, ``convertible`` (:func:`convert_tile_cache`) or ``mismatch`` for one tile's
    cache."""
    try:
        read_tile_features(folder, tile, extractor)
    except CacheMissingError:
        return "missing"
    except CacheConvertibleError:
        return "convertible"
    except CacheCorruptError:
        return "corrupt"
    except CacheMismatchError:
        return "mismatch"
    return "ok"


def verify_caches(
    folder: MapFolder, manifest: MapManifest, confs: list[str] | None = None
) -> list[CacheProblem]:
    """Check every feature cache of the map: readable, of its tile's checksum and of one configuration.

    A configuration folder listed in ``map.json`` ``features`` must hold a cache for every tile; caches of a
    registry configuration must match its current hash (and weights, where they are installed here).
    ``confs``: check only these configurations, each required in full (a flight bundle holds a chosen few).
    """
    problems: list[CacheProblem] = []
    root = folder.root / "features"
    if confs is not None:
        names = set(confs)
    else:
        names = set(manifest.features)
        if root.is_dir():
            names |= {p.name for p in root.iterdir() if p.is_dir()}
    tile_ids = {t.id for t in manifest.tiles}
    for name in sorted(names):
        summary = manifest.features.get(name, {})
        declared_hash = summary.get("config_hash")
        expected = expected_identity(name)
        hint = recompute_hint(folder, name)
        plain = recompute_hint(folder, name, overwrite=False)
        hashes: set[str] = set()
        current = resolve_conf(name) if name in CONFS else None
        convertible = False
        for tile in manifest.tiles:
            path = folder.cache_path(name, tile.id)
            if not folder.is_file(path):
                if name in manifest.features or confs is not None:
                    problems.append(CacheProblem(name, tile.id, "missing", f"{path} is missing; run {plain}"))
                continue
            try:
                feats, meta = load_cache_file(path, folder)
            except CacheCorruptError as exc:
                problems.append(CacheProblem(name, tile.id, "corrupt", f"{exc}; run {plain}"))
                continue
            stored_conf = meta.get("conf")
            if not isinstance(stored_conf, dict) or config_hash(stored_conf) != meta.get("config_hash"):
                problems.append(CacheProblem(name, tile.id, "corrupt", f"{path} metadata hash does not match its conf"))
                continue
            chash = declared_hash or (expected[0] if expected else meta["config_hash"])
            wsha = expected[1] if expected and chash == expected[0] else None
            try:
                _check_identity(path, meta, tile, chash, wsha, hint)
                if feats.image_size != (tile.width, tile.height):
                    raise CacheMismatchError(f"{path} is for a {feats.image_size} image, tile is "
                                             f"{tile.width}x{tile.height}; run {hint}")
            except CacheMismatchError as exc:
                problems.append(CacheProblem(name, tile.id, "mismatch", str(exc)))
                continue
            hashes.add(str(meta["config_hash"]))
            if current is not None and meta["config_hash"] != config_hash(current):
                convertible = convertible or convertible_from(meta, current) is not None
        if expected and hashes and hashes != {expected[0]}:
            problems.append(CacheProblem(name, "*", "mismatch", f"caches in features/{name} were made with another "
                                         f"configuration than this wildnav's {name!r}; run "
                                         + (f"{convert_hint(folder, name)} (converts their descriptors to "
                                            f"{current['descriptor_dtype']}, no re-extraction)"
                                            if convertible and current else hint)))
        conf_dir = folder.features_dir(name)
        if folder.is_dir(conf_dir):
            for p in folder.iter_files(conf_dir, "*.npz"):
                if p.stem not in tile_ids and not p.name.startswith("."):
                    problems.append(CacheProblem(name, p.stem, "orphan", f"{p} belongs to no tile of the map"))
    return problems


def features_summary(manifest: MapManifest, extractor: Any) -> dict[str, Any]:
    """The ``map.json`` ``features`` entry for ``extractor`` from the tiles' keypoint counts."""
    counts = [t.keypoints[extractor.name] for t in manifest.tiles if extractor.name in t.keypoints]
    arr = np.asarray(counts, np.int64) if counts else np.zeros(0, np.int64)
    return {
        "model": extractor.conf["model"],
        "config_hash": extractor.config_hash,
        "weights_sha256": extractor.weights_sha256,
        "conf": extractor.conf,
        "tiles_cached": len(counts),
        "tiles_total": len(manifest.tiles),
        "keypoints_total": int(arr.sum()),
        "keypoints_min": int(arr.min()) if len(arr) else 0,
        "keypoints_mean": round(float(arr.mean()), 1) if len(arr) else 0.0,
        "keypoints_max": int(arr.max()) if len(arr) else 0,
        "tiles_without_keypoints": int((arr == 0).sum()),
        "updated": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def update_features_summary(folder: MapFolder, manifest: MapManifest, extractor: Any, *, save: bool = True) -> None:
    """Record ``extractor``'s summary in ``manifest.features`` (and save ``map.json`` via MapFolder.save)."""
    manifest.features[extractor.name] = features_summary(manifest, extractor)
    if save:
        folder.save(manifest)
