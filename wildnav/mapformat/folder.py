"""A map folder on disk: the paths of its parts, member access, and its manifest read and written.

:class:`MapFolder` serves its members through methods (:meth:`MapFolder.open_file`, :meth:`MapFolder.read_bytes`,
...), so that a flight bundle read in place (:class:`wildnav.mapformat.bundle.BundleFolder`) serves the same code
paths as a folder.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from wildnav.atomic import write_json_atomic, write_text_atomic
from wildnav.errors import MapFormatError
from wildnav.mapformat.manifest import MapManifest, TileRecord, map_csv_text
from wildnav.mapformat.names import CACHE_SUFFIX, CSV_NAME, FEATURES_DIR, MANIFEST_NAME, TILES_DIR


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()


class MapFolder:
    """A map folder on disk: paths of its parts and its manifest.

    Readers go through the member methods (:meth:`open_file`, :meth:`read_bytes`, :meth:`file_stat`,
    :meth:`is_file`, :meth:`is_dir`), so that a flight bundle read in place (:class:`wildnav.mapformat.BundleFolder`)
    serves the same code paths as a folder.
    """

    read_only = False  # True for a map that cannot be written to (a bundle file)

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    # -- member access (overridden by a bundle read in place) -----------------------------------------------
    def open_file(self, path: Path) -> IO[bytes]:
        """Open a file of the map (a path under :attr:`root`) for binary reading."""
        return open(path, "rb")

    def read_bytes(self, path: Path) -> bytes:
        with self.open_file(path) as fh:
            return fh.read()

    def file_stat(self, path: Path) -> tuple[int, int]:
        """(size in bytes, mtime in ns) of a file of the map; FileNotFoundError when absent."""
        st = path.stat()
        return st.st_size, st.st_mtime_ns

    def file_sha256(self, path: Path) -> str:
        return sha256_file(path)

    def is_file(self, path: Path) -> bool:
        return path.is_file()

    def is_dir(self, path: Path) -> bool:
        return path.is_dir()

    def iter_files(self, folder: Path, pattern: str = "*") -> Iterator[Path]:
        """The files directly in ``folder`` (under :attr:`root`) matching ``pattern``, sorted."""
        return iter(sorted(p for p in folder.glob(pattern) if p.is_file())) if folder.is_dir() else iter(())

    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST_NAME

    @property
    def tiles_dir(self) -> Path:
        return self.root / TILES_DIR

    def exists(self) -> bool:
        return self.manifest_path.is_file()

    def tile_path(self, tile: TileRecord | str) -> Path:
        if isinstance(tile, TileRecord):
            return self.root / tile.file
        return self.tiles_dir / f"{tile}.tif"

    def features_dir(self, conf_name: str) -> Path:
        return self.root / FEATURES_DIR / conf_name

    def cache_path(self, conf_name: str, tid: str) -> Path:
        return self.features_dir(conf_name) / f"{tid}{CACHE_SUFFIX}"

    def load(self) -> MapManifest:
        """Read and validate ``map.json``; raise :class:`MapFormatError` with a clear message."""
        if not self.root.is_dir():
            raise MapFormatError(f"map folder {self.root} does not exist")
        if not self.manifest_path.is_file():
            raise MapFormatError(f"{self.root} is not a map folder: {MANIFEST_NAME} is missing")
        try:
            data = json.loads(self.manifest_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise MapFormatError(f"cannot read {self.manifest_path}: {exc}") from exc
        return MapManifest.from_json(data)

    def save(self, manifest: MapManifest) -> None:
        """Write ``map.json`` and ``map.csv`` atomically."""
        write_json_atomic(self.manifest_path, manifest.to_json())
        write_text_atomic(self.root / CSV_NAME, map_csv_text(manifest))


