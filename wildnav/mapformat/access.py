"""Open a map: a map folder, or a flight bundle file (``.wnav``) read in place."""

from __future__ import annotations

from pathlib import Path

from wildnav.errors import MapFormatError
from wildnav.mapformat.bundle import BundleFolder, is_bundle_file
from wildnav.mapformat.folder import MapFolder
from wildnav.mapformat.manifest import MapManifest
from wildnav.mapformat.names import BUNDLE_SUFFIX


def open_map(root: str | Path) -> MapFolder:
    """A map folder, or a flight bundle file (``.wnav``) read in place.

    A file that is not a bundle is refused by what it is (:class:`~wildnav.errors.MapFormatError`), never taken
    for a missing folder."""
    path = Path(root)
    if path.is_file():
        if is_bundle_file(path):
            return BundleFolder(path)
        kind = "a ZIP archive without bundle.json first" if _is_zip(path) else "not a ZIP archive"
        hint = "" if path.suffix == BUNDLE_SUFFIX else f" (tilegen pack makes a {BUNDLE_SUFFIX} bundle file)"
        raise MapFormatError(f"{path} is a file but not a wildnav flight bundle: {kind}{hint}")
    return MapFolder(path)


def load_map(root: str | Path) -> tuple[MapFolder, MapManifest]:
    """Open a map folder (or a ``.wnav`` bundle file) and read its manifest."""
    folder = open_map(root)
    return folder, folder.load()


def _is_zip(path: Path) -> bool:
    try:
        with path.open("rb") as fh:
            return fh.read(4) == b"PK\x03\x04"
    except OSError:
        return False
