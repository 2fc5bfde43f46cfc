"""``tilegen pack`` / ``tilegen unpack``: flight bundles (format in :mod:`wildnav.mapformat.bundle`).

:func:`plan_bundle` lists what a bundle of a map holds (names, sizes, sha256, where each member's bytes come
from) without writing anything; :func:`pack` writes it as one deterministic ZIP file (fixed mtimes and
permissions, sorted members, caches stored, text deflated) and :func:`unpack` extracts it atomically, checking
every member as it goes.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import shutil
import tempfile
import time
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from tilegen import __version__
from wildnav.atomic import atomic_path
from wildnav.errors import BundleError, InvalidInputError, WeightsError, WildnavError
from wildnav.features import get_extractor
from wildnav.features.cache import read_cache_arrays, verify_caches
from wildnav.features.onnx_models import (
    EXPORT_FORMAT,
    MAP_MODELS_DIR,
    OPSET,
    conf_model_keys,
    default_onnx_dir,
    export_members,
    lightglue_key_for,
    read_meta,
)
from wildnav.features.pyramid import DEFAULT_CAMERA, level_names, levels_for_flights
from wildnav.features.registry import feature_levels, level_base, resolve_conf
from wildnav.features.tilestore import load_tile_features
from wildnav.index import (
    INDEX_LISTS,
    INDEX_META,
    INDEX_TRAINED,
    IndexConfig,
    IndexMeta,
    StaleIndexError,
    TileIndex,
    check_index,
    index_paths,
    index_sha256,
    rejoin_index,
    split_index,
)
from wildnav.mapformat import (
    ATTRIBUTION_NAME,
    BUNDLE_MANIFEST,
    CSV_NAME,
    FIXED_MTIME,
    FIXED_MTIME_NS,
    MANIFEST_NAME,
    PREVIEWS_DIR,
    SUMS_NAME,
    TILE_MODES,
    BundleFolder,
    BundleInfo,
    MapFolder,
    MapManifest,
    is_bundle_file,
    open_map,
    read_tile_rgb,
    sha256_file,
    sums_text,
)

log = logging.getLogger(__name__)

FIXED_DATE_TIME = (2000, 1, 1, 0, 0, 0)  # = FIXED_MTIME as a ZIP date (UTC)
PREVIEW_MAX_SIDE = 350  # px, long side of a tile preview (1400x1200 tiles: 350x300, about 25 KB)
PREVIEW_QUALITY = 80
MODEL_MODES = ("auto", "onnx", "none")
_COMPRESSED_SUFFIXES = (".json", ".csv", ".txt", "SHA256SUMS")
_UNITS = {"": 1, "B": 1, "K": 10**3, "KB": 10**3, "M": 10**6, "MB": 10**6, "G": 10**9, "GB": 10**9,
          "T": 10**12, "TB": 10**12, "KIB": 2**10, "MIB": 2**20, "GIB": 2**30, "TIB": 2**40}


def parse_size(text: str) -> int:
    """``2GB``, ``500 MB``, ``1.5GiB``, ``123456`` -> bytes; anything else is an :class:`InvalidInputError`."""
    s = text.strip().upper().replace(" ", "")
    num = s.rstrip("KMGTIB")
    unit = s[len(num):]
    try:
        value = float(num)
    except ValueError:
        value = -1.0
    if unit not in _UNITS or value <= 0:
        raise InvalidInputError(f"--max-size: cannot read {text!r} as a size (e.g. 2GB, 500MB, 1.5GiB)")
    return int(value * _UNITS[unit])


def human(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"


@dataclass
class Member:
    """One member of a bundle: its name, size and sha256, and its bytes (a file of the map, or generated)."""

    name: str
    size: int
    sha256: str
    path: Path | None = None
    data: bytes | None = None

    @property
    def compress(self) -> bool:
        return self.name.endswith(_COMPRESSED_SUFFIXES)

    def open(self) -> Any:
        return open(self.path, "rb") if self.path is not None else io.BytesIO(self.data or b"")


def _data_member(name: str, data: bytes) -> Member:
    return Member(name, len(data), hashlib.sha256(data).hexdigest(), data=data)


def _file_member(name: str, path: Path) -> Member:
    return Member(name, path.stat().st_size, sha256_file(path), path=path)


@dataclass
class BundlePlan:
    """What a bundle of a map holds, in archive order (``bundle.json`` and ``SHA256SUMS`` first)."""

    map_dir: Path
    manifest: MapManifest
    info: BundleInfo
    members: list[Member] = field(default_factory=list)

    @property
    def member_bytes(self) -> int:
        return sum(m.size for m in self.members)

    def estimated_size(self) -> int:
        """An upper bound of the ZIP file's size (headers, zip64 records, every member stored)."""
        total = 22 + 56 + 20
        for m in self.members:
            n = len(m.name.encode())
            total += 30 + 46 + 2 * n + 2 * 28 + m.size + (m.size // 16_000 + 16 if m.compress else 0)
        return total

    def sums(self) -> dict[str, str]:
        return {m.name: m.sha256 for m in self.members if m.name != SUMS_NAME}


def tiles_area_km2(manifest: MapManifest) -> float:
    """Ground area covered by the map's tiles (union of their footprints, map CRS metres), in km²."""
    import numpy as np

    if not manifest.tiles:
        return 0.0
    b = np.array([t.bounds() for t in manifest.tiles])  # left, bottom, right, top
    xs, ys = np.unique(b[:, [0, 2]]), np.unique(b[:, [1, 3]])
    cx, cy = (xs[:-1] + xs[1:]) / 2, (ys[:-1] + ys[1:]) / 2  # cell centres of the compressed grid
    covered = np.zeros((len(cy), len(cx)), bool)
    for left, bottom, right, top in b:
        covered[np.ix_((cy > bottom) & (cy < top), (cx > left) & (cx < right))] = True
    cell = np.outer(np.diff(ys), np.diff(xs))
    return float((cell * covered).sum()) / 1e6


def resolve_extractors(manifest: MapManifest, folder: MapFolder, extractors: Iterable[str] | None,
                       flights: tuple[tuple[float, float], str | None] | None = None) -> list[str]:
    """The extractor confs to pack: the ones asked for (else ``aliked``, else the map's only one), each with the
    pyramid levels of it that the map records; with ``flights`` (altitude range, camera preset), only the levels
    photos of those flights are matched on (:func:`wildnav.features.pyramid.levels_for_flights`)."""
    on_disk = {p.name for p in (folder.root / "features").glob("*") if p.is_dir()}
    have = sorted(on_disk)  # caches present (a conf only listed in map.json has none to pack)
    wanted = sorted(set(extractors or []))
    if not wanted:

        bases = sorted({level_base(c) for c in have})
        if "aliked" in have:
            wanted = ["aliked"]
        elif len(bases) == 1 and bases[0] in have:
            wanted = bases
        else:
            raise InvalidInputError(f"map {folder.root} has caches of {', '.join(have) or 'no extractor'}; choose "
                                    "with --extractor NAME (repeat it for several)")
    for conf in wanted:
        if conf not in have:
            raise InvalidInputError(f"map {folder.root} has no {conf} feature caches; compute them with "
                                    f"`tilegen features --map {folder.root} --extractor {conf}`")

    # the coarser pyramid levels the map records go with their base: `wildnav run` uses them (wildnav.features.pyramid)
    levels = {lvl for conf in wanted for lvl in feature_levels(conf, fine=True)[1:] if lvl in manifest.features}
    if flights is not None:

        altitude, camera = flights
        size = (manifest.tile_width, manifest.tile_height)
        needed = {lvl for conf in wanted
                  for lvl in levels_for_flights(conf, manifest.gsd_m, size, altitude, camera or DEFAULT_CAMERA)}
        levels &= needed
    missing = sorted(lvl for lvl in levels if lvl not in on_disk)
    if missing:
        raise InvalidInputError(f"map {folder.root} records {missing[0]} caches but has none; compute them with "
                                f"`tilegen features --map {folder.root} --extractor {missing[0].split('-')[0]}`")
    return sorted(set(wanted) | levels)


def make_preview(folder: MapFolder, tile: Any, max_side: int = PREVIEW_MAX_SIDE) -> bytes:
    """A small JPEG of a tile (nodata black), deterministic bytes (no metadata)."""
    from PIL import Image


    rgb, valid = read_tile_rgb(folder, tile, max_side=max_side)
    rgb = rgb.copy()
    rgb[~valid] = 0
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=PREVIEW_QUALITY, optimize=False, progressive=False)
    return buf.getvalue()


def plan_bundle(
    map_dir: str | Path,
    extractors: Iterable[str] | None = None,
    tiles: str = "none",
    *,
    preview_max_side: int = PREVIEW_MAX_SIDE,
    check_caches: bool = True,
    flights: tuple[tuple[float, float], str | None] | None = None,
    progress: Callable[[Iterable[Any]], Iterable[Any]] | None = None,
    models: str = "auto",
    onnx_dir: str | Path | None = None,
) -> BundlePlan:
    """Everything a bundle of ``map_dir`` would hold; raise before anything is written when the map cannot be
    packed (incomplete map, missing or bad caches, a stale index, a tile file that differs from ``map.json``).

    ``models``: ``onnx`` packs the ONNX models of the packed configurations (``models/onnx/``, from ``onnx_dir``,
    default :func:`~wildnav.features.onnx_models.default_onnx_dir`, exported there first when missing or made
    from other weights than the caches); ``auto`` does so when they can be had (else warns and packs none);
    ``none`` packs none (the drone then needs torch, or models of its own)."""

    if tiles not in TILE_MODES:
        raise InvalidInputError(f"--tiles must be one of {', '.join(TILE_MODES)}, got {tiles!r}")
    if models not in MODEL_MODES:
        raise InvalidInputError(f"--models must be one of {', '.join(MODEL_MODES)}, got {models!r}")
    root = Path(map_dir)
    if root.is_file():
        raise InvalidInputError(f"{root} is a file: pack takes a map folder (maps/NAME)")
    folder = MapFolder(root)
    manifest = folder.load()
    if not manifest.tiles:
        raise InvalidInputError(f"map {root} has no tiles")
    if manifest.missing or not manifest.complete:
        raise InvalidInputError(f"map {root} is incomplete ({len(manifest.missing)} tile(s) missing): re-run the build "
                                "before packing it")
    confs = resolve_extractors(manifest, folder, extractors, flights)
    if check_caches:
        bad = verify_caches(folder, manifest, confs=confs)
        if bad:
            raise BundleError(f"map {root}: {len(bad)} feature-cache problem(s), first: {bad[0]}")
    walk: Callable[[Iterable[Any]], Iterable[Any]] = progress or (lambda xs: xs)
    members: list[Member] = [_file_member(MANIFEST_NAME, folder.manifest_path), _file_member(CSV_NAME, root / CSV_NAME)]
    if (root / ATTRIBUTION_NAME).is_file():
        members.append(_file_member(ATTRIBUTION_NAME, root / ATTRIBUTION_NAME))
    entries: dict[str, dict[str, Any]] = {}
    for conf in confs:
        chash = str(manifest.features.get(conf, {}).get("config_hash", ""))
        for t in walk(manifest.tiles):
            members.append(_file_member(f"features/{conf}/{t.id}.npz", folder.cache_path(conf, t.id)))
        faiss_path, meta_path = index_paths(folder, conf)
        has_index = faiss_path.is_file() and meta_path.is_file()
        if has_index:
            try:
                meta = IndexMeta.from_json(json.loads(meta_path.read_text(encoding="utf-8")))
                check_index(meta, folder, manifest, conf, chash or meta.config_hash)
            except (StaleIndexError, ValueError) as exc:
                raise BundleError(f"map {root}: {exc}") from exc
            chash = chash or meta.config_hash
            for t in meta.tiles:  # the unpacked caches carry the bundle's fixed mtime: no re-hash at flight time
                t.cache_mtime_ns = FIXED_MTIME_NS
            index_members, index_sha = _index_members(folder, conf, meta, faiss_path)
            members += index_members
            members.append(_data_member(f"features/{conf}/{INDEX_META}",
                                        (json.dumps(meta.to_json(), indent=2) + "\n").encode()))
        elif len(manifest.tiles) >= 64:
            log.warning("map %s has no %s tile index: `wildnav run` will rank every tile (slow on a large map); "
                        "run `tilegen index --map %s --extractor %s` before packing", root, conf, root, conf)
        entries[conf] = {"config_hash": chash, "caches": len(manifest.tiles), "index": has_index}
        if has_index:
            entries[conf]["index_sha256"] = index_sha  # of the index the flight side rebuilds (tilegen verify)
            entries[conf]["index_codes"] = "caches" if len(index_members) == 2 else "stored"
    if tiles == "preview":
        for t in walk(manifest.tiles):
            members.append(_data_member(f"{PREVIEWS_DIR}/{t.id}.jpg", make_preview(folder, t, preview_max_side)))
    elif tiles == "full":
        for t in walk(manifest.tiles):
            m = _file_member(t.file, folder.tile_path(t))
            if m.sha256 != t.sha256:
                raise BundleError(f"map {root}: {t.file} does not match its sha256 in map.json (run tilegen verify)")
            members.append(m)
    members += _layer_members(folder, manifest, confs, tiles)  # a refreshed map's layers (tilegen refresh)
    model_entry: dict[str, Any] = {}
    if models != "none":
        model_list, model_entry = onnx_model_members(folder, manifest, confs, onnx_dir, required=models == "onnx")
        members += model_list
    members.sort(key=lambda m: m.name)
    info = BundleInfo(name=manifest.name, map_settings_hash=manifest.settings_hash, extractors=entries, tiles=tiles,
                      tile_count=len(manifest.tiles), area_km2=round(tiles_area_km2(manifest), 6),
                      members=len(members) + 1, member_bytes=sum(m.size for m in members),
                      tool_version=f"tilegen {__version__}",
                      preview_max_side=preview_max_side if tiles == "preview" else None, models=model_entry)
    head = _data_member(BUNDLE_MANIFEST, (json.dumps(info.to_json(), indent=2) + "\n").encode())
    members.insert(0, head)
    sums = _data_member(SUMS_NAME, sums_text({m.name: m.sha256 for m in members}).encode())
    members.insert(1, sums)
    return BundlePlan(root, manifest, info, members)


def onnx_model_members(folder: MapFolder, manifest: MapManifest, confs: list[str], onnx_dir: str | Path | None,
                       required: bool) -> tuple[list[Member], dict[str, Any]]:
    """The ONNX models flight needs for ``confs`` as bundle members under ``models/onnx/``, and their
    ``bundle.json`` entry. Models missing from ``onnx_dir``, of another export format, or exported from other
    weights than the caches were made with are exported first (torch, kornia and the ``onnx`` extra). When they
    cannot be had: an error if ``required``, else a warning and no members."""
    variants: dict[str, str] = {}  # extractor weight key -> the weights sha256 its caches were made with
    for conf in confs:
        model_keys = conf_model_keys(resolve_conf(conf))
        if model_keys and manifest.tiles:
            _, meta = read_cache_arrays(folder.cache_path(conf, manifest.tiles[0].id), folder)
            variants.setdefault(model_keys[0], str(meta.get("weights_sha256", "")))
    if not variants:
        if required:
            raise InvalidInputError(f"--models onnx: none of {', '.join(confs)} has ONNX models (ALIKED or DISK "
                                    "only)")
        return [], {}
    src = Path(onnx_dir).expanduser() if onnx_dir else default_onnx_dir()
    keys = [*sorted(variants), *dict.fromkeys(lightglue_key_for(v) for v in sorted(variants))]
    stale = [k for k in keys if not _exported_from(src, k, variants.get(k))]
    if stale:
        try:
            from wildnav.features.onnx_export import export_models  # torch, kornia, onnxscript: build side only

            log.info("exporting the ONNX models %s into %s (about a minute)", ", ".join(stale), src)
            export_models(src, variants=tuple(sorted(variants)))
        except (ImportError, WildnavError) as exc:
            msg = (f"cannot export the ONNX models for the bundle ({exc}); pip install 'wildnav[onnx]', or pack "
                   "with --models none")
            if required:
                raise BundleError(msg) from None
            log.warning("%s: the bundle carries no ONNX models, so the drone needs torch", msg)
            return [], {}
        bad = [k for k in keys if not _exported_from(src, k, variants.get(k))]
        if bad:
            raise BundleError(f"the ONNX export of {bad[0]} in {src} was made from other weights than the map's "
                              "caches; rebuild the caches or export from their weights")
    members, sources = [], {}
    for key in keys:
        for rel in export_members(key):
            members.append(_file_member(f"{MAP_MODELS_DIR}/{rel}", src / rel))
        sources[key] = str(read_meta(src / export_members(key)[0]).get("source_sha256", ""))
    entry = {"onnx": {"dir": MAP_MODELS_DIR, "format": EXPORT_FORMAT, "opset": OPSET, "source_sha256": sources,
                      "files": len(members), "bytes": sum(m.size for m in members)}}
    return members, entry


def _exported_from(folder: Path, key: str, weights_sha256: str | None) -> bool:
    """Whether ``folder`` holds a complete export of ``key`` of today's format (from ``weights_sha256``, if
    given)."""
    try:
        metas = [read_meta(folder / rel) for rel in export_members(key) if rel.endswith(".onnx")]
    except WeightsError:
        return False
    files = all((folder / rel).is_file() for rel in export_members(key))
    return files and all(m.get("format") == EXPORT_FORMAT and (not weights_sha256 or m.get("source_sha256") ==
                                                                weights_sha256) for m in metas)  # fmt: skip


def _index_members(folder: MapFolder, conf: str, meta: Any, faiss_path: Path) -> tuple[list[Member], str]:
    """A tile index as bundle members, and its sha256: without its codes (:func:`wildnav.index.split_index`),
    once re-encoding the vectors from the caches has given the folder's index byte for byte; else as it is."""
    import faiss


    whole = _file_member(f"features/{conf}/{faiss_path.name}", faiss_path)
    parts = split_index(faiss.read_index(str(faiss_path)))
    if parts is None:
        return [whole], whole.sha256
    trained, lists = parts
    if index_sha256(rejoin_index(folder, meta, trained, lists)) != whole.sha256:
        log.warning("%s: re-encoding from the caches does not give this index; packing its codes", faiss_path)
        return [whole], whole.sha256
    return [_data_member(f"features/{conf}/{INDEX_TRAINED}", trained),
            _data_member(f"features/{conf}/{INDEX_LISTS}", lists)], whole.sha256


def _zipinfo(m: Member) -> zipfile.ZipInfo:
    zi = zipfile.ZipInfo(m.name, date_time=FIXED_DATE_TIME)
    zi.create_system = 3  # unix: the permission bits below are honoured by unzip
    zi.external_attr = 0o644 << 16
    zi.compress_type = zipfile.ZIP_DEFLATED if m.compress else zipfile.ZIP_STORED
    if m.compress:
        attr = "compress_level" if hasattr(zi, "compress_level") else "_compresslevel"  # Python >= 3.13 | older
        setattr(zi, attr, 9)
    return zi


def write_bundle(plan: BundlePlan, out: Path, progress: Callable[[Iterable[Any]], Iterable[Any]] | None = None) -> Path:
    """Write ``plan`` as a ZIP file at ``out`` atomically (deterministic bytes)."""
    walk: Callable[[Iterable[Any]], Iterable[Any]] = progress or (lambda xs: xs)
    with atomic_path(out) as tmp, zipfile.ZipFile(tmp, "w", allowZip64=True) as zf:
        for m in walk(plan.members):
            digest = hashlib.sha256()
            with m.open() as src, zf.open(_zipinfo(m), "w", force_zip64=m.size >= 2**31) as dst:
                while block := src.read(1 << 20):
                    digest.update(block)
                    dst.write(block)
            if digest.hexdigest() != m.sha256:
                raise BundleError(f"{m.path or m.name} changed while it was being packed; pack again", m.name)
    return out


@dataclass
class PackReport:
    """What :func:`pack` wrote and measured."""

    path: Path
    info: BundleInfo
    size_bytes: int
    map_bytes: int
    load_time_s: float | None
    load_note: str = ""

    @property
    def per_km2(self) -> float:
        return self.size_bytes / max(self.info.area_km2, 1e-12)

    @property
    def per_tile(self) -> float:
        return self.size_bytes / max(self.info.tile_count, 1)

    def lines(self) -> list[str]:
        i = self.info
        out = [f"{self.path}: {human(self.size_bytes)}, {i.members + 1} members, {i.tile_count} tiles, "
               f"{', '.join(i.extractors)} caches{' + index' if all(e['index'] for e in i.extractors.values()) else ''}"
               f", tiles: {i.tiles}",
               f"size       {human(self.per_km2)} per km² ({i.area_km2:.3f} km²), {human(self.per_tile)} per tile; "
               f"{self.size_bytes / max(self.map_bytes, 1):.1%} of the map folder ({human(self.map_bytes)})"]
        onnx = i.models.get("onnx")
        if onnx:
            out.append(f"models     {onnx['files'] // 2} ONNX models ({human(onnx['bytes'])}): the drone runs them "
                       "on ONNX Runtime, without torch")
        elif any(resolve_conf(level_base(c))["model"] != "sift" for c in i.extractors):
            out.append("models     none: the drone needs torch and kornia (or ONNX models of its own)")
        if self.load_time_s is not None:
            out.append(f"load       `wildnav run --map {self.path.name}` loads it in {self.load_time_s:.2f} s "
                       f"(model loading not included; {self.load_note})")
        return out


def folder_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def measure_load(bundle: Path, conf: str) -> tuple[float, str]:
    """Seconds ``wildnav run`` takes to open ``bundle`` and read what it needs at start, and the ranking it gets:
    for each pyramid level of ``conf`` the bundle holds, its tile index (the caches are then read lazily), else
    every cache (exhaustive ranking). The models are loaded first, outside the timing."""

    for name in feature_levels(conf, fine=True):  # models load once per process: load them first, outside the timing
        with contextlib.suppress(WildnavError, KeyError, ValueError):
            get_extractor(name)
    t0 = time.perf_counter()
    folder = open_map(bundle)
    manifest = folder.load()
    notes = []
    for name in level_names(manifest, conf):
        if not folder.is_dir(folder.features_dir(name)):
            continue
        ext = get_extractor(name)
        try:
            # as the flight loads it (wildnav run's default --index-lists disk): the lists moved to a temporary file
            TileIndex.load(folder, manifest, name, ext.config_hash, config=IndexConfig(lists_on_disk=True))
            notes.append("ranking: tile index")
        except StaleIndexError:
            load_tile_features(folder, manifest, ext)
            notes.append("ranking: exhaustive")
    dt = time.perf_counter() - t0
    close = getattr(folder, "close", None)
    if close is not None:
        close()
    return dt, notes[0] if notes else "no caches"


def pack(
    map_dir: str | Path,
    out: str | Path,
    *,
    extractors: Iterable[str] | None = None,
    tiles: str = "none",
    max_size: int | None = None,
    measure: bool = True,
    flights: tuple[tuple[float, float], str | None] | None = None,
    progress: Callable[[Iterable[Any]], Iterable[Any]] | None = None,
    models: str = "auto",
    onnx_dir: str | Path | None = None,
) -> PackReport:
    """Pack ``map_dir`` into the bundle file ``out``; a bundle over ``max_size`` bytes is refused before writing.
    ``flights`` (altitude range, camera preset): pack only the pyramid levels those flights need."""
    out = Path(out)
    if out.suffix != ".wnav":
        log.warning("%s: flight bundles are named *.wnav (wildnav run recognises them by content anyway)", out)
    plan = plan_bundle(map_dir, extractors, tiles, flights=flights, progress=progress, models=models,
                       onnx_dir=onnx_dir)
    est = plan.estimated_size()
    if max_size is not None and est > max_size:
        raise BundleError(f"the bundle of {plan.map_dir} would be {human(est)} ({est} bytes), over --max-size "
                          f"{human(max_size)}; nothing written (try --tiles none, or fewer --extractor)")
    write_bundle(plan, out, progress=progress)
    size = out.stat().st_size
    load_s, note = measure_load(out, next(iter(plan.info.extractors))) if measure else (None, "")
    return PackReport(out, plan.info, size, folder_bytes(plan.map_dir), load_s, note)


def _safe_name(name: str) -> str:
    p = PurePosixPath(name)
    if p.is_absolute() or ".." in p.parts or not p.parts or "\\" in name:
        raise BundleError(f"member {name!r} has an unsafe path", name)
    return name


def unpack(bundle_path: str | Path, out: str | Path, progress: Callable[[Iterable[Any]], Iterable[Any]] | None = None
           ) -> Path:
    """Extract a bundle into the new folder ``out``: complete and verified, or not there at all."""
    src, out = Path(bundle_path), Path(out)
    if not src.is_file():
        raise InvalidInputError(f"{src} is not a file")
    if not is_bundle_file(src):
        raise BundleError(f"{src} is not a wildnav flight bundle (made by tilegen pack)")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InvalidInputError(f"{out} already exists: unpack into a new folder")
    walk: Callable[[Iterable[Any]], Iterable[Any]] = progress or (lambda xs: xs)
    out.parent.mkdir(parents=True, exist_ok=True)
    with BundleFolder(src) as b:
        names = set(b.names())
        missing = sorted(set(b.sums) - names)
        if missing:
            raise BundleError(f"bundle {src}: member {missing[0]} is listed in {SUMS_NAME} but absent", missing[0])
        extra = sorted(names - set(b.sums) - {SUMS_NAME})
        if extra:
            raise BundleError(f"bundle {src}: member {extra[0]} is not listed in {SUMS_NAME}", extra[0])
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".part", dir=out.parent))
        try:
            tmp.chmod(0o755)
            for name in walk(sorted(names)):
                b.extract_member(_safe_name(name), tmp / name)
            for d in sorted({p for p in tmp.rglob("*") if p.is_dir()}, reverse=True):
                os.utime(d, ns=(FIXED_MTIME_NS, FIXED_MTIME_NS))
            if out.exists():
                out.rmdir()
            tmp.rename(out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    _fsync_dir(out.parent)
    return out


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


__all__ = ["FIXED_MTIME", "BundlePlan", "Member", "PackReport", "pack", "parse_size", "plan_bundle", "unpack"]


def _layer_members(folder: MapFolder, manifest: MapManifest, confs: list[str], tiles: str) -> list[Member]:
    """The members of a refreshed map's layers (``layers/<name>/``): each layer's ``map.json``, its caches of the
    packed confs, their tile index files, and its tiles with ``--tiles full`` (previews are of the original only)."""
    from wildnav.mapformat import layer_records

    out: list[Member] = []
    for rec in layer_records(manifest):
        lroot = folder.root / rec.path
        lm = MapFolder(lroot).load()
        out.append(_file_member(f"{rec.path}/{MANIFEST_NAME}", lroot / MANIFEST_NAME))
        for conf in confs:
            cdir = lroot / "features" / conf
            for t in lm.tiles:
                if (cdir / f"{t.id}.npz").is_file():
                    out.append(_file_member(f"{rec.path}/features/{conf}/{t.id}.npz", cdir / f"{t.id}.npz"))
            for name in ("index.faiss", INDEX_META):
                if (cdir / name).is_file():
                    out.append(_file_member(f"{rec.path}/features/{conf}/{name}", cdir / name))
        if tiles == "full":
            out += [_file_member(f"{rec.path}/{t.file}", lroot / t.file) for t in lm.tiles]
    return out
