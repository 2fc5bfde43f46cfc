"""Session-scoped models, textures and small map folders for the feature tests."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from tests.features.featkit import TILE_H, TILE_W, make_map
from wildnav.features import Extractor, get_extractor
from wildnav.features.synthetic import textured_image, warp_homography, warped_copy
from wildnav.mapformat import MapFolder, MapManifest


@pytest.fixture(scope="session")
def aliked() -> Extractor:
    return get_extractor("aliked", threads=2)


@pytest.fixture(scope="session")
def disk() -> Extractor:
    """DISK with real weights, capped at 768 keypoints (LightGlue's CPU time grows with the keypoint count)."""
    return get_extractor("disk", threads=2, overrides={"max_keypoints": 768})


@pytest.fixture(scope="session")
def sift() -> Extractor:
    return get_extractor("sift", threads=2)


@pytest.fixture(scope="session")
def texture() -> np.ndarray:
    return textured_image(TILE_W, TILE_H, seed=3)


@pytest.fixture(scope="session")
def warped(texture: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(warped copy of ``texture``, the true homography): rotation, scale, perspective, brightness."""
    h = warp_homography(TILE_W, TILE_H, angle_deg=25.0, scale=0.85, perspective=2e-4)
    return warped_copy(texture, h, gain=1.2, bias=10.0), h


@pytest.fixture
def map_factory(tmp_path: Path) -> Callable[..., tuple[MapFolder, MapManifest]]:
    def factory(name: str = "m", **kw) -> tuple[MapFolder, MapManifest]:
        return make_map(tmp_path / name, **kw)

    return factory
