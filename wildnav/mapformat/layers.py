"""Refreshed imagery layers of a map (format version 2): ``layers/<name>/``, written by ``tilegen refresh``.

A layer is the imagery of the tiles a flight's fixed photos covered, projected into the map's own grid: a map
folder of its own (``layers/<name>/map.json``, ``tiles/``, ``features/<conf>/``, the tile index), of the same
CRS, ground resolution and tile ids as the map, listing only the tiles it touched. The map's ``map.json`` names
its layers (:class:`LayerRecord`, oldest first); the original tiles and caches stay as they were.

In flight, a layer tile is one more candidate beside the original tile of the same id: its id is
``<tile-id>@<layer>`` (:func:`layered_id`) inside the localizer, and a result names the grid tile and the layer
apart (:func:`split_layered_id`). :class:`LayerFolder` reads a layer through its map's member API, so a layer
inside a flight bundle (read in place) serves the same code paths as one in a folder.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from wildnav.errors import MapFormatError
from wildnav.mapformat.folder import MapFolder
from wildnav.mapformat.manifest import MapManifest, TileRecord
from wildnav.mapformat.names import LAYERS_DIR

LAYER_SEP = "@"  # tile id inside the localizer: <tile-id>@<layer> (tile ids never hold it)
BASE_LAYER = "base"  # the name results give the map's original imagery
LAYER_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


def check_layer_name(name: str) -> str:
    """``name`` when it is a valid layer name (letters, digits, ``.``, ``_``, ``-``; not ``base``), else raise."""
    if not LAYER_NAME_RE.match(name) or name == BASE_LAYER:
        raise MapFormatError(f"layer name {name!r} is not valid: letters, digits, '.', '_' and '-' (not "
                             f"{BASE_LAYER!r}), at most 64 characters")
    return name


def layered_id(tile_id: str, layer: str | None) -> str:
    """The localizer's id of ``tile_id`` on ``layer`` (the plain id for the original imagery)."""
    return tile_id if not layer or layer == BASE_LAYER else f"{tile_id}{LAYER_SEP}{layer}"


def split_layered_id(tid: str) -> tuple[str, str]:
    """``(grid tile id, layer name)`` of a localizer tile id (layer :data:`BASE_LAYER` for an original tile)."""
    tile, sep, layer = tid.partition(LAYER_SEP)
    return tile, layer if sep else BASE_LAYER


@dataclass
class LayerRecord:
    """One refreshed layer, as the map's ``map.json`` ``layers`` list records it (provenance included)."""

    name: str
    path: str  # relative to the map folder: layers/<name>
    created: str  # UTC ISO-8601: when the refresh wrote it
    captured: str  # UTC ISO-8601: capture time of the newest photo used (the layer's date)
    tiles: list[str] = field(default_factory=list)  # grid tile ids it holds
    flight: dict[str, Any] = field(default_factory=dict)  # photos folder, results CSV and its sha256, photo counts
    thresholds: dict[str, Any] = field(default_factory=dict)  # the bars a fix passed
    quality: dict[str, dict[str, Any]] = field(default_factory=dict)  # tile id -> photos, coverage, stale, ...
    refused: dict[str, str] = field(default_factory=dict)  # photo -> why it was not used
    features: list[str] = field(default_factory=list)  # extractor confs cached on the layer
    tool_version: str = ""

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name, "path": self.path, "created": self.created, "captured": self.captured,
            "tiles": list(self.tiles), "flight": self.flight, "thresholds": self.thresholds, "quality": self.quality,
            "refused": self.refused, "features": list(self.features), "tool_version": self.tool_version,
        }  # fmt: skip

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> LayerRecord:
        try:
            return cls(
                name=check_layer_name(str(d["name"])), path=str(d["path"]), created=str(d.get("created", "")),
                captured=str(d.get("captured", "")), tiles=[str(t) for t in d.get("tiles", [])],
                flight=dict(d.get("flight", {})), thresholds=dict(d.get("thresholds", {})),
                quality={str(k): dict(v) for k, v in d.get("quality", {}).items()},
                refused={str(k): str(v) for k, v in d.get("refused", {}).items()},
                features=[str(f) for f in d.get("features", [])], tool_version=str(d.get("tool_version", "")),
            )  # fmt: skip
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise MapFormatError(f"malformed layer entry in map.json: {exc!r}") from exc


def layer_records(manifest: MapManifest) -> list[LayerRecord]:
    """The map's layers, oldest first (by capture time, then creation)."""
    recs = [LayerRecord.from_json(d) for d in manifest.layers]
    return sorted(recs, key=lambda r: (r.captured, r.created))


class LayerFolder(MapFolder):
    """A layer of a map (``layers/<name>/``), read and written through its map's member access (folder or bundle)."""

    def __init__(self, parent: MapFolder, name: str) -> None:
        super().__init__(parent.root / LAYERS_DIR / check_layer_name(name))
        self.parent, self.name = parent, name
        self.read_only = parent.read_only

    def open_file(self, path: Path) -> IO[bytes]:
        return self.parent.open_file(path)

    def file_stat(self, path: Path) -> tuple[int, int]:
        return self.parent.file_stat(path)

    def file_sha256(self, path: Path) -> str:
        return self.parent.file_sha256(path)

    def is_file(self, path: Path) -> bool:
        return self.parent.is_file(path)

    def is_dir(self, path: Path) -> bool:
        return self.parent.is_dir(path)

    def iter_files(self, folder: Path, pattern: str = "*") -> Iterator[Path]:
        return self.parent.iter_files(folder, pattern)

    def exists(self) -> bool:
        return self.is_file(self.manifest_path)

    def load(self) -> MapManifest:
        if not self.is_file(self.manifest_path):
            raise MapFormatError(f"layer {self.name} of map {self.parent.root} is missing its map.json "
                                 f"({self.manifest_path}); re-run tilegen refresh")
        try:
            data = json.loads(self.read_bytes(self.manifest_path).decode("utf-8"))
        except (OSError, ValueError) as exc:
            raise MapFormatError(f"cannot read {self.manifest_path}: {exc}") from exc
        return MapManifest.from_json(data)


def open_layers(folder: MapFolder, manifest: MapManifest) -> list[tuple[LayerRecord, LayerFolder, MapManifest]]:
    """Every layer the map names, oldest first, with its folder and manifest (tiles the map lacks left out)."""
    known = {t.id for t in manifest.tiles}
    out = []
    for rec in layer_records(manifest):
        lf = LayerFolder(folder, rec.name)
        lm = lf.load()
        lm.tiles = [t for t in lm.tiles if t.id in known]
        out.append((rec, lf, lm))
    return out


def layer_tile(tile: TileRecord, layer: str) -> TileRecord:
    """A layer's tile as the localizer sees it: id ``<tile-id>@<layer>``, file relative to the map folder."""
    return TileRecord(
        id=layered_id(tile.id, layer), file=f"{LAYERS_DIR}/{layer}/{tile.file}", row=tile.row, col=tile.col,
        width=tile.width, height=tile.height, transform=tile.transform, corners=dict(tile.corners),
        valid_fraction=tile.valid_fraction, sha256=tile.sha256, keypoints=dict(tile.keypoints), crs=tile.crs,
    )  # fmt: skip


def freshest_layer(manifest: MapManifest) -> dict[str, str]:
    """Grid tile id -> name of the newest layer holding it (tiles on no layer are left out)."""
    out: dict[str, str] = {}
    for rec in layer_records(manifest):  # oldest first: newer ones overwrite
        for tid in rec.tiles:
            out[tid] = rec.name
    return out
