"""Flight bundles (``.wnav``): the part of a map that flight needs, in one checksummed file, read in place.

A bundle is a ZIP archive (any ``unzip`` lists and extracts it). Members, in this order::

    bundle.json                       format "wildnav-bundle" v1: what the bundle holds (this module's reader)
    SHA256SUMS                        sha256 of every other member, in ``sha256sum -c`` layout
    map.json, map.csv, ATTRIBUTION.txt
    features/<conf>/<tile-id>.npz     the chosen extractors' caches (ZIP_STORED: read with no inflation)
    features/<conf>/index.json        their tile index, when the map has one: its metadata, and the index
    features/<conf>/index.trained.faiss, index.lists.npy   without its codes, which are re-encoded from the
                                      caches at load (wildnav.index.split_index); or index.faiss, whole
    models/onnx/...                   the ONNX Runtime models of the packed configurations (wildnav models export
                                      layout: <key>.onnx + <key>.json), so the drone needs no torch
    previews/<tile-id>.jpg            with --tiles preview: a small JPEG of each tile
    tiles/<tile-id>.tif               with --tiles full

Every member has the same fixed mtime (:data:`FIXED_MTIME`), so the same map packs to the same bytes.
:class:`BundleFolder` serves a bundle file through the :class:`~wildnav.mapformat.MapFolder` member API without
unpacking it: each member read is checked against ``SHA256SUMS`` (and the ZIP CRC-32) as it is read, so a
corrupted member is refused by name, at flight time too. :func:`verify_bundle` checks a bundle file or an
unpacked bundle folder completely.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import os
import struct
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from wildnav.errors import BundleError
from wildnav.mapformat.folder import MapFolder
from wildnav.mapformat.manifest import MapManifest
from wildnav.mapformat.names import (
    BUNDLE_FORMAT,
    BUNDLE_MANIFEST,
    BUNDLE_VERSION,
    MANIFEST_NAME,
    SUMS_NAME,
)

TILE_MODES = ("none", "preview", "full")
FIXED_MTIME = 946_684_800  # 2000-01-01T00:00:00Z, the mtime of every member (packed and unpacked)
FIXED_MTIME_NS = FIXED_MTIME * 1_000_000_000


@dataclass(frozen=True)
class BundleProblem:
    """One fault found by :func:`verify_bundle`."""

    kind: str  # truncated | checksum | missing | extra | unreadable | manifest | cache-* | index | preview
    member: str
    message: str


@dataclass
class BundleInfo:
    """``bundle.json``."""

    name: str
    map_settings_hash: str
    extractors: dict[str, dict[str, Any]]  # conf -> {config_hash, caches, index}
    tiles: str  # none | preview | full
    tile_count: int
    area_km2: float
    members: int
    member_bytes: int
    tool_version: str
    preview_max_side: int | None = None
    models: dict[str, Any] = field(default_factory=dict)  # runtime -> {dir, format, opset, source_sha256, files, bytes}
    format: str = BUNDLE_FORMAT
    format_version: int = BUNDLE_VERSION
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in ("format", "format_version", "name", "map_settings_hash", "tool_version",
                                           "tiles", "preview_max_side", "tile_count", "area_km2", "extractors",
                                           "members", "member_bytes")}
        if self.models:  # absent from bundles without models: their bytes are as before
            d["models"] = self.models
        d.update(self.extra)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> BundleInfo:
        if d.get("format") != BUNDLE_FORMAT:
            raise BundleError(f"not a wildnav flight bundle (format={d.get('format')!r})", BUNDLE_MANIFEST)
        if d.get("format_version") != BUNDLE_VERSION:
            raise BundleError(f"bundle format version {d.get('format_version')} is not supported (this wildnav "
                              f"reads {BUNDLE_VERSION})", BUNDLE_MANIFEST)
        try:
            return cls(name=str(d["name"]), map_settings_hash=str(d["map_settings_hash"]),
                       extractors={str(k): dict(v) for k, v in d["extractors"].items()}, tiles=str(d["tiles"]),
                       tile_count=int(d["tile_count"]), area_km2=float(d["area_km2"]), members=int(d["members"]),
                       member_bytes=int(d["member_bytes"]), tool_version=str(d.get("tool_version", "")),
                       preview_max_side=d.get("preview_max_side"),
                       models={str(k): dict(v) for k, v in (d.get("models") or {}).items()})
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise BundleError(f"malformed {BUNDLE_MANIFEST}: {exc!r}", BUNDLE_MANIFEST) from exc


def sums_text(sums: dict[str, str]) -> str:
    """``SHA256SUMS`` text (``sha256sum`` layout, sorted by member name)."""
    return "".join(f"{sha}  {name}\n" for name, sha in sorted(sums.items()))


def parse_sums(text: str) -> dict[str, str]:
    """Member name -> sha256 from ``SHA256SUMS`` text; a malformed line is a :class:`BundleError`."""
    out: dict[str, str] = {}
    for i, line in enumerate(text.splitlines(), 1):
        sha, sep, name = line.partition("  ")
        if not sep or len(sha) != 64 or not all(c in "0123456789abcdef" for c in sha) or not name:
            raise BundleError(f"{SUMS_NAME} line {i} is malformed: {line[:80]!r}", SUMS_NAME)
        out[name] = sha
    return out


def is_bundle_file(path: str | Path) -> bool:
    """True when ``path`` is a ZIP file whose first member is ``bundle.json`` (also when it is cut off later)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(30 + len(BUNDLE_MANIFEST))
    except OSError:
        return False
    return head[:4] == b"PK\x03\x04" and head[30:] == BUNDLE_MANIFEST.encode()


def truncation_report(path: str | Path) -> tuple[str | None, str]:
    """(cut-off member or None, message) from a sequential scan of the ZIP local headers of a damaged bundle."""
    size = Path(path).stat().st_size
    last = None
    with open(path, "rb") as fh:
        off = 0
        while True:
            fh.seek(off)
            head = fh.read(30)
            if len(head) < 30 or head[:4] != b"PK\x03\x04":
                break
            _, _, flag, _, _, _, _, csize, _, nlen, xlen = struct.unpack("<IHHHHHIIIHH", head)
            raw = fh.read(nlen)
            name = raw.decode("utf-8", "replace")
            extra = fh.read(xlen)
            if len(raw) < nlen or len(extra) < xlen:
                return name or None, f"member {name!r} is cut off in its header"
            if csize == 0xFFFFFFFF:  # zip64: sizes in the extra field
                i = 0
                while i + 4 <= len(extra):
                    hid, hlen = struct.unpack("<HH", extra[i:i + 4])
                    if hid == 1 and hlen >= 16:
                        _, csize = struct.unpack("<QQ", extra[i + 4:i + 20])
                    i += 4 + hlen
            start = off + 30 + nlen + xlen
            if start + csize > size:
                return name, f"member {name} is cut off ({max(0, size - start)} of {csize} bytes present)"
            last = name
            off = start + csize + (16 if flag & 8 else 0)
    where = f"after member {last}" if last else "at the start"
    return None, f"the ZIP central directory is missing or damaged ({where}): the file is truncated or corrupted"


class _CheckedReader:
    """A member's byte stream that hashes what is read and refuses the member when it differs from SHA256SUMS."""

    def __init__(self, fh: IO[bytes], name: str, sha256: str | None, bundle: Path) -> None:
        self._fh, self.name, self._expected, self._bundle = fh, name, sha256, bundle
        self._digest = hashlib.sha256()
        self._done = False

    def read(self, n: int = -1) -> bytes:
        try:
            data = self._fh.read(n)
        except (zipfile.BadZipFile, zlib.error, EOFError) as exc:  # CRC-32 mismatch, or a damaged deflate stream
            raise BundleError(f"bundle {self._bundle}: member {self.name} is corrupted ({exc})", self.name) from exc
        self._digest.update(data)
        if not data or n < 0:
            self._finish()
        return data

    def _finish(self) -> None:
        if self._done:
            return
        self._done = True
        if self._expected is not None and self._digest.hexdigest() != self._expected:
            raise BundleError(f"bundle {self._bundle}: member {self.name} does not match its sha256 in {SUMS_NAME} "
                              "(corrupted)", self.name)

    def close(self) -> None:
        try:
            if not self._done:
                self.read()  # the rest, so the checksum covers the whole member
        finally:
            self._fh.close()

    def __enter__(self) -> _CheckedReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _open_zip(path: Path) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        member, msg = truncation_report(path) if path.is_file() else (None, str(exc))
        raise BundleError(f"bundle {path}: {msg}", member) from exc


class BundleFolder(MapFolder):
    """A ``.wnav`` bundle file read in place through the :class:`MapFolder` member API (read-only).

    Paths are ``root / member`` as for a folder (``root`` is the bundle file). Members are read straight from
    the file (no temporary copy); every read is checked against ``SHA256SUMS``.
    """

    read_only = True

    def __init__(self, path: str | Path) -> None:
        super().__init__(path)
        self._zip = _open_zip(self.root)
        self._names = {i.filename: i for i in self._zip.infolist()}
        if SUMS_NAME not in self._names or BUNDLE_MANIFEST not in self._names:
            self._zip.close()
            if is_bundle_file(self.root):  # the directory found is not the bundle's own (e.g. a cache's, once cut)
                member, msg = truncation_report(self.root)
                raise BundleError(f"bundle {self.root}: {msg}", member)
            raise BundleError(f"{self.root} is not a wildnav bundle (no {SUMS_NAME} or {BUNDLE_MANIFEST})")
        self.sums = parse_sums(self._read_member(SUMS_NAME, None).decode("utf-8", "replace"))
        try:
            self.info = BundleInfo.from_json(json.loads(self._read_member(BUNDLE_MANIFEST)))
        except json.JSONDecodeError as exc:
            raise BundleError(f"bundle {self.root}: {BUNDLE_MANIFEST} is not JSON ({exc})", BUNDLE_MANIFEST) from exc
        self._dirs = {n.rsplit("/", i)[0] for n in self._names for i in range(1, n.count("/") + 1)}

    def close(self) -> None:
        self._zip.close()

    def __enter__(self) -> BundleFolder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def member(self, path: Path | str) -> str:
        """The member name of a path under :attr:`root` (or a member name itself)."""
        p = Path(path)
        try:
            return p.relative_to(self.root).as_posix()
        except ValueError:
            return p.as_posix()

    def names(self) -> list[str]:
        return list(self._names)

    def _read_member(self, name: str, sha: str | bool | None = True) -> bytes:
        expected = self.sums.get(name) if sha is True else (sha or None)
        with self._open(name, expected) as fh:
            return fh.read()

    def _open(self, name: str, expected: str | None) -> _CheckedReader:
        if name not in self._names:
            raise FileNotFoundError(f"{self.root}: no member {name}")
        try:
            raw = self._zip.open(name)
        except (zipfile.BadZipFile, ValueError, OSError) as exc:
            raise BundleError(f"bundle {self.root}: member {name} is unreadable ({exc})", name) from exc
        return _CheckedReader(raw, name, expected, self.root)

    def extract_member(self, name: str, target: Path) -> None:
        """Copy member ``name`` into the file ``target`` (checked against ``SHA256SUMS`` as it is read; flushed to
        disk), with the bundle's fixed mtime."""
        target.parent.mkdir(parents=True, exist_ok=True)
        with self.open_file(self.root / name) as src, open(target, "wb") as dst:
            while block := src.read(1 << 20):
                dst.write(block)
            dst.flush()
            os.fsync(dst.fileno())
        os.utime(target, ns=(FIXED_MTIME_NS, FIXED_MTIME_NS))

    def open_file(self, path: Path) -> IO[bytes]:
        name = self.member(path)
        if name not in self.sums and name != SUMS_NAME:
            if name in self._names:
                raise BundleError(f"bundle {self.root}: member {name} is not listed in {SUMS_NAME}", name)
            raise FileNotFoundError(f"{self.root}: no member {name}")
        return self._open(name, self.sums.get(name))  # type: ignore[return-value]

    def file_stat(self, path: Path) -> tuple[int, int]:
        info = self._names.get(self.member(path))
        if info is None:
            raise FileNotFoundError(2, "No such member", str(path))
        return info.file_size, FIXED_MTIME_NS

    def file_sha256(self, path: Path) -> str:
        name = self.member(path)
        if name not in self.sums:
            raise FileNotFoundError(2, "No such member", str(path))
        return self.sums[name]

    def is_file(self, path: Path) -> bool:
        return self.member(path) in self._names

    def is_dir(self, path: Path) -> bool:
        return self.member(path) in self._dirs

    def iter_files(self, folder: Path, pattern: str = "*") -> Iterator[Path]:
        prefix = self.member(folder).rstrip("/") + "/"
        hits = sorted(n for n in self._names if n.startswith(prefix) and "/" not in n[len(prefix):]
                      and fnmatch.fnmatch(n[len(prefix):], pattern))
        return iter(self.root / n for n in hits)

    def load(self) -> MapManifest:
        try:
            return MapManifest.from_json(json.loads(self._read_member(MANIFEST_NAME)))
        except FileNotFoundError as exc:
            raise BundleError(f"bundle {self.root} has no {MANIFEST_NAME}", MANIFEST_NAME) from exc
        except json.JSONDecodeError as exc:
            raise BundleError(f"bundle {self.root}: {MANIFEST_NAME} is not JSON ({exc})", MANIFEST_NAME) from exc
