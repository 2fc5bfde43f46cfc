"""A small registry of imagery providers (name -> URL template and terms), extendable by a user file.

Built-in entries whose terms forbid bulk or offline copies are listed only so that ``tilegen build``
can refuse them with a clear reason. A user adds their own (licensed WMTS, an own tile server, ...) in a
JSON file: ``$TILEGEN_PROVIDERS`` or ``$XDG_CONFIG_HOME/tilegen/providers.json``
(``~/.config/tilegen/providers.json``), or ``--providers FILE``::

    {"myortho": {"url": "https://tiles.example.org/ortho/{z}/{x}/{y}.jpg", "max_zoom": 20,
                 "attribution": "(c) Example County", "licence": "CC-BY-4.0",
                 "offline_allowed": true, "max_connections": 2}}

Never put an API key in the registry; a template may reference an environment variable as
``{env:NAME}``, resolved when the URL is built.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from wildnav.errors import InvalidInputError


@dataclass(frozen=True)
class Provider:
    """An imagery tile service and the terms it is used under."""

    name: str
    url: str
    max_zoom: int = 19
    min_zoom: int = 0
    attribution: str = ""
    licence: str = ""
    offline_allowed: bool = False
    max_connections: int = 2
    tms: bool = False
    kind: str = "xyz"  # "xyz" or "wms"
    placeholder_sha256: tuple[str, ...] = ()
    terms_url: str = ""
    note: str = ""

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["placeholder_sha256"] = list(self.placeholder_sha256)
        return d


BUILTIN: dict[str, Provider] = {
    p.name: p
    for p in (
        Provider(
            name="usgs-imagery",
            url="https://basemap.nationalmap.gov/arcgis/rest/services/USGSImageryOnly/MapServer/tile/{z}/{y}/{x}",
            max_zoom=16,
            attribution="USGS The National Map: Orthoimagery",
            licence="Public domain (US Government work)",
            offline_allowed=True,
            terms_url="https://www.usgs.gov/information-policies-and-instructions/copyrights-and-credits",
            note="United States only; zoom 16 is about 2.4 m/px at the equator",
        ),
        Provider(
            name="osm",
            url="https://tile.openstreetmap.org/{z}/{x}/{y}.png",
            attribution="© OpenStreetMap contributors",
            licence="ODbL-1.0",
            offline_allowed=False,
            terms_url="https://operations.osmfoundation.org/policies/tiles/",
            note="bulk downloading, including for offline use, is prohibited by the tile usage policy",
        ),
        Provider(
            name="esri-world-imagery",
            url="https://server.arcgisonline.com/ArcGIS/rest/services/World_Imagery/MapServer/tile/{z}/{y}/{x}",
            max_zoom=19,
            attribution="Esri, Maxar, Earthstar Geographics, and the GIS User Community",
            licence="Esri Master License Agreement",
            offline_allowed=False,
            terms_url="https://doc.arcgis.com/en/arcgis-online/reference/display-copyrights.htm",
            note="automated fetching and offline copies outside ArcGIS are not permitted",
        ),
    )
}

_FIELDS = set(Provider.__dataclass_fields__)


def user_config_path() -> Path:
    """Where the user's provider file is looked up when ``--providers`` is not given."""
    env = os.environ.get("TILEGEN_PROVIDERS")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "tilegen" / "providers.json"


def _provider_from(name: str, d: dict[str, Any], path: Path) -> Provider:
    if not isinstance(d, dict):
        raise InvalidInputError(f"provider {name!r} in {path} must be an object")
    unknown = set(d) - _FIELDS
    if unknown:
        raise InvalidInputError(f"provider {name!r} in {path} has unknown keys: {', '.join(sorted(unknown))}")
    if "url" not in d:
        raise InvalidInputError(f"provider {name!r} in {path} has no 'url'")
    d = {**d, "name": name}
    d["placeholder_sha256"] = tuple(d.get("placeholder_sha256", ()))
    try:
        return Provider(**d)
    except TypeError as exc:
        raise InvalidInputError(f"provider {name!r} in {path}: {exc}") from exc


def load_providers(path: str | Path | None = None) -> dict[str, Provider]:
    """Built-in providers updated with the user's file (``path`` or the default location, when present)."""
    registry = dict(BUILTIN)
    cfg = Path(path).expanduser() if path else user_config_path()
    if path and not cfg.is_file():
        raise InvalidInputError(f"provider file {cfg} does not exist")
    if cfg.is_file():
        try:
            data = json.loads(cfg.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise InvalidInputError(f"cannot read provider file {cfg}: {exc}") from exc
        if not isinstance(data, dict):
            raise InvalidInputError(f"provider file {cfg} must hold a JSON object of name -> provider")
        for name, d in data.items():
            registry[name] = _provider_from(name, d, cfg)
    return registry


__all__ = ["BUILTIN", "Provider", "load_providers", "user_config_path"]
