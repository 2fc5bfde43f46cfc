"""Fixtures for the scale/tracking tests (helpers in scalekit.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from scalekit import make_map

from wildnav.mapfolder import MapFolder


@pytest.fixture()
def small_map(tmp_path: Path) -> MapFolder:
    return make_map(tmp_path / "map", rows=4, cols=5)
