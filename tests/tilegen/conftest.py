"""Fixtures for the tilegen tests (helpers live in tgkit.py)."""

from __future__ import annotations

import io
import sys
from collections.abc import Iterator
from pathlib import Path

# This folder is named like the package: when pytest puts tests/ on sys.path (bare `pytest`, rootdir
# conftest), ``import tilegen`` would resolve to this folder as a namespace package. Make the project
# root win.
_ROOT = str(Path(__file__).resolve().parents[2])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
if "tilegen" in sys.modules and getattr(sys.modules["tilegen"], "__file__", None) is None:
    for _name in [m for m in sys.modules if m == "tilegen" or m.startswith("tilegen.")]:
        del sys.modules[_name]

import pytest  # noqa: E402
from PIL import Image  # noqa: E402
from tgkit import SyntheticRaster, TileServer, make_raster, start_server  # noqa: E402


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
