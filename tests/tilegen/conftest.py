"""Fixtures for the tilegen tests (helpers live in tgkit.py)."""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path

import pytest
from PIL import Image

from tests.tilegen.tgkit import SyntheticRaster, TileServer, make_raster, start_server


@pytest.fixture
def utm_raster(tmp_path: Path) -> SyntheticRaster:
    """UTM 35N at 60.4 N, 1 m pixels, nodata block."""
    return make_raster(tmp_path / "utm60n.tif", "EPSG:32635", (27.0, 60.4), (400, 300), 1.0, nodata_block=True)


@pytest.fixture
def tile_server() -> Iterator[TileServer]:
    img = Image.new("RGB", (256, 256), (200, 200, 200))
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    ts = start_server(TileServer(placeholder=buf.getvalue()))
    yield ts
    ts.stop()


@pytest.fixture(autouse=True)
def _isolated_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Never touch the real ~/.cache/tilegen or ~/.config/tilegen in tests."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg-config"))
    monkeypatch.delenv("TILEGEN_PROVIDERS", raising=False)
    import tilegen.http

    monkeypatch.setattr(tilegen.http, "DEFAULT_CACHE_DIR", tmp_path / "default-cache")
    import tilegen.build

    monkeypatch.setattr(tilegen.build, "DEFAULT_CACHE_DIR", tmp_path / "default-cache")
