"""Tile imagery for the steps that draw it (plots, match pictures): the GeoTIFF, or a flight bundle's preview.

A flight bundle packed with ``--tiles none`` holds no imagery; ``--tiles preview`` holds a small JPEG per tile
(``previews/<tile-id>.jpg``). :func:`read_tile_rgb` returns the best there is, and raises
:class:`~wildnav.errors.ImageReadError` with one clear sentence when there is none.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from wildnav.errors import ImageReadError, MapFormatError
from wildnav.mapformat.folder import MapFolder
from wildnav.mapformat.manifest import MapManifest, TileRecord
from wildnav.mapformat.names import PREVIEWS_DIR


def preview_path(folder: MapFolder, tile: TileRecord | str) -> Path:
    """Where a bundle keeps the preview JPEG of ``tile``."""
    tid = tile.id if isinstance(tile, TileRecord) else tile
    return folder.root / PREVIEWS_DIR / f"{tid}.jpg"


def imagery_kind(folder: MapFolder, manifest: MapManifest) -> str:
    """``full`` (every tile GeoTIFF is there), ``preview`` (previews only) or ``none``."""
    if not manifest.tiles:
        return "none"
    if all(folder.is_file(folder.tile_path(t)) for t in manifest.tiles):
        return "full"
    if all(folder.is_file(preview_path(folder, t)) for t in manifest.tiles):
        return "preview"
    return "none"


def no_imagery_message(folder: MapFolder, what: str) -> str:
    return (f"{what} needs the map's tile imagery, and {folder.root} has none (a flight bundle packed with "
            "--tiles none); use the full map folder, or a bundle packed with --tiles full")


def require_full_imagery(folder: MapFolder, manifest: MapManifest, what: str) -> None:
    """Raise :class:`MapFormatError` unless every tile GeoTIFF of the map is present (on disk)."""
    kind = imagery_kind(folder, manifest) if not folder.read_only else "bundle"
    if kind == "full":
        return
    if kind == "bundle":
        raise MapFormatError(f"{what} needs a map folder with its tile imagery, not the bundle file {folder.root}; "
                             "unpack a bundle packed with --tiles full (tilegen unpack), or use the full map folder")
    extra = " (it holds only previews)" if kind == "preview" else ""
    raise MapFormatError(no_imagery_message(folder, what) + extra)


def read_tile_rgb(folder: MapFolder, tile: TileRecord, max_side: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The tile as (HxWx3 uint8 RGB, HxW bool valid) at full size, or at most ``max_side`` px on its long side.

    From the GeoTIFF when present, else from the bundle preview resized to the tile's pixel grid (so tile pixel
    coordinates stay valid); neither: :class:`ImageReadError` naming what is needed.
    """
    import cv2

    w, h = tile.width, tile.height
    f = max(1, int(np.ceil(max(w, h) / max_side))) if max_side else 1
    shape = (max(1, h // f), max(1, w // f))
    path = folder.tile_path(tile)
    if folder.is_file(path):
        import rasterio
        from rasterio.io import MemoryFile

        try:
            if type(folder) is MapFolder:
                ds_ctx = rasterio.open(path)
            else:
                mem = MemoryFile(folder.read_bytes(path))
                ds_ctx = mem.open()
            with ds_ctx as ds:
                img = ds.read([1, 2, 3], out_shape=(3, *shape))
                valid = ds.dataset_mask(out_shape=shape) > 0
        except (rasterio.RasterioIOError, OSError) as exc:
            raise ImageReadError(f"cannot read tile {path}: {exc}") from exc
        if img.dtype != np.uint8:
            img = np.clip(img.astype(np.float64) * (255.0 / max(float(img.max()), 1e-9)), 0, 255).astype(np.uint8)
        return np.ascontiguousarray(np.moveaxis(img, 0, -1)), valid
    pv = preview_path(folder, tile)
    if folder.is_file(pv):
        from PIL import Image

        try:
            with Image.open(io.BytesIO(folder.read_bytes(pv))) as im:
                small = np.asarray(im.convert("RGB"))
        except (OSError, ValueError) as exc:
            raise ImageReadError(f"cannot read preview {pv}: {exc}") from exc
        rgb = cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)
        valid = rgb.max(axis=2) > 0 if tile.valid_fraction < 1.0 else np.ones(shape, bool)
        return rgb, valid
    raise ImageReadError(no_imagery_message(folder, f"drawing tile {tile.id}"))
