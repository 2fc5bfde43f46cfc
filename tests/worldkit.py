"""The small synthetic world and its real SIFT map, built the way several suites need them.

``tests/conftest.py`` builds the 960 x 720 px world and its map once per session (``small_world``,
``small_world_map``) for tests/scale and tests/mavlink; tests/bundle builds a smaller world (640 x 480 px) with
the same recipe. A map is built by ``tilegen build --features sift`` into 320x240 tiles, which also writes its
tile index.
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

WORLD_SIZE_PX = (960, 720)
WORLD_GSD_M = 0.5
WORLD_SEED = 4
MAP_TILE_SIZE = "320x240"


def make_world(path: Path, size_px: tuple[int, int] = WORLD_SIZE_PX) -> Path:
    """A synthetic world raster at 0.5 m/px (seed 4, no overviews)."""
    from wildnav.world import generate_world

    return generate_world(path, size_px=size_px, gsd_m=WORLD_GSD_M, seed=WORLD_SEED, overviews=False)


def build_sift_map(world: Path, out: Path) -> Path:
    """``tilegen build --features sift`` of ``world`` into ``out`` (320x240 tiles, one worker), index included."""
    from typer.testing import CliRunner

    from tilegen.cli import app as tilegen_app

    res = CliRunner().invoke(tilegen_app, ["-q", "build", "--source", str(world), "--out", str(out),
                                           "--tile-size", MAP_TILE_SIZE, "--features", "sift", "--workers", "1"])
    assert res.exit_code == 0, res.output
    return out


def copy_map(src: Path, dst: Path) -> Path:
    """A private copy of a map folder, mtimes kept (so its tile index stays fresh), for a test that changes it."""
    shutil.copytree(src, dst, copy_function=shutil.copy2)
    return dst


def tree_state(root: Path) -> dict[str, tuple[int, int, str]]:
    """Every file under ``root``: relative path -> (size, mtime in ns, sha256)."""
    return {p.relative_to(root).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns,
                                             hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(root.rglob("*")) if p.is_file()}  # fmt: skip


def assert_unchanged(root: Path, before: dict[str, tuple[int, int, str]], copy_fixture: str) -> None:
    """A shared map is as it was built: no file added, removed, rewritten or touched."""
    after = tree_state(root)
    changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    assert not changed, f"a test changed the shared map {root} (take {copy_fixture} to change a map): {changed}"
