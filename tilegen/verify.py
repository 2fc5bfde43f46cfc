"""``tilegen verify``: check a flight bundle completely (members, manifest, caches and tile index).

Reading a bundle (:class:`wildnav.mapformat.BundleFolder`) checks each member as it is read; this module checks
all of them at once, and the caches and the index structurally, which needs the feature and retrieval layers.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from wildnav.atomic import is_partial
from wildnav.errors import BundleError, WildnavError
from wildnav.features.cache import verify_caches
from wildnav.index import IndexMeta, StaleIndexError, check_index, index_paths, index_sha256, load_compact
from wildnav.mapformat import (
    BUNDLE_MANIFEST,
    INDEX_LISTS,
    INDEX_TRAINED,
    MANIFEST_NAME,
    PREVIEWS_DIR,
    SUMS_NAME,
    BundleFolder,
    BundleInfo,
    BundleProblem,
    MapFolder,
    MapManifest,
    parse_sums,
    sha256_file,
)


def _dir_members(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and not is_partial(p))


def verify_bundle(path: str | Path, *, check_caches: bool = True) -> tuple[BundleInfo | None, list[BundleProblem]]:
    """Check a bundle file or an unpacked bundle folder: every member against ``SHA256SUMS``, nothing missing or
    extra, ``bundle.json`` against what is there, and (``check_caches``) every cache and index structurally."""
    path = Path(path)
    problems: list[BundleProblem] = []
    if path.is_dir():
        folder: MapFolder = MapFolder(path)
        sums_path = path / SUMS_NAME
        if not sums_path.is_file():
            return None, [BundleProblem("missing", SUMS_NAME, f"{path} is not an unpacked bundle ({SUMS_NAME} is "
                                        "missing)")]
        try:
            sums = parse_sums(sums_path.read_text(encoding="utf-8", errors="replace"))
        except BundleError as exc:
            return None, [BundleProblem("checksum", SUMS_NAME, str(exc))]
        present = set(_dir_members(path)) - {SUMS_NAME}
        for name in sorted(set(sums) & present):
            if sha256_file(path / name) != sums[name]:
                problems.append(BundleProblem("checksum", name, f"{name} does not match its sha256 in {SUMS_NAME}"))
    else:
        try:
            folder = BundleFolder(path)
        except BundleError as exc:
            return None, [BundleProblem("truncated" if "cut off" in str(exc) or "truncated" in str(exc)
                                        else "unreadable", exc.member or "-", str(exc))]
        sums = folder.sums  # type: ignore[attr-defined]
        present = set(folder.names()) - {SUMS_NAME}  # type: ignore[attr-defined]
        for name in sorted(set(sums) & present):
            try:
                folder._read_member(name)  # type: ignore[attr-defined]
            except BundleError as exc:
                problems.append(BundleProblem("checksum", name, str(exc)))
    for name in sorted(set(sums) - present):
        problems.append(BundleProblem("missing", name, f"{name} is listed in {SUMS_NAME} but absent"))
    for name in sorted(present - set(sums)):
        problems.append(BundleProblem("extra", name, f"{name} is not listed in {SUMS_NAME}"))
    info: BundleInfo | None = None
    bad = {p.member for p in problems}
    if BUNDLE_MANIFEST in bad or MANIFEST_NAME in bad:
        return None, problems
    try:
        info = BundleInfo.from_json(json.loads(folder.read_bytes(folder.root / BUNDLE_MANIFEST)))
        manifest = folder.load()
    except (BundleError, ValueError, OSError) as exc:
        problems.append(BundleProblem("manifest", getattr(exc, "member", None) or BUNDLE_MANIFEST, str(exc)))
        return info, problems
    if info.members != len(sums) or info.map_settings_hash != manifest.settings_hash:
        problems.append(BundleProblem("manifest", BUNDLE_MANIFEST, f"{BUNDLE_MANIFEST} describes {info.members} "
                                      f"members of map {info.map_settings_hash}; the bundle holds {len(sums)} of map "
                                      f"{manifest.settings_hash}"))
    if check_caches and not problems:
        problems.extend(_content_problems(folder, manifest, info))
    return info, problems


def _content_problems(folder: MapFolder, manifest: MapManifest, info: BundleInfo) -> list[BundleProblem]:
    out = [BundleProblem(f"cache-{p.kind}", f"features/{p.conf}/{p.tile}.npz", p.message)
           for p in verify_caches(folder, manifest, confs=sorted(info.extractors))]
    for conf, entry in sorted(info.extractors.items()):
        _, meta_path = index_paths(folder, conf)
        if not entry.get("index"):
            continue
        try:
            meta = IndexMeta.from_json(json.loads(folder.read_bytes(meta_path)))
            check_index(meta, folder, manifest, conf, str(entry.get("config_hash")), verify="full")
            if entry.get("index_codes") == "caches":  # re-encoded from the caches at load: check it gives the index
                _check_rebuilt_index(folder, meta, entry)
        except (WildnavError, OSError, ValueError) as exc:
            out.append(BundleProblem("index", folder.member(meta_path) if isinstance(folder, BundleFolder)
                                     else meta_path.relative_to(folder.root).as_posix(), str(exc)))
    for t in manifest.tiles:
        if info.tiles == "preview" and not folder.is_file(folder.root / PREVIEWS_DIR / f"{t.id}.jpg"):
            out.append(BundleProblem("preview", f"{PREVIEWS_DIR}/{t.id}.jpg", "the preview of this tile is missing"))
        if info.tiles == "full" and not folder.is_file(folder.tile_path(t)):
            out.append(BundleProblem("missing", t.file, "the tile imagery is missing"))
        elif info.tiles == "full" and folder.file_sha256(folder.tile_path(t)) != t.sha256:
            out.append(BundleProblem("checksum", t.file, f"{t.file} does not match its sha256 in map.json"))
    return out


def _check_rebuilt_index(folder: MapFolder, meta: Any, entry: dict[str, Any]) -> None:
    """Raise unless the index re-encoded from the caches is the one packed (sha256 in ``bundle.json``)."""

    d = index_paths(folder, meta.conf)[0].parent
    if index_sha256(load_compact(folder, meta, d / INDEX_TRAINED, d / INDEX_LISTS)) != entry.get("index_sha256"):
        raise StaleIndexError("the index re-encoded from the caches differs from the one packed (sha256)")
