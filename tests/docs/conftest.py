"""Fixtures for the docs tests: the sandbox the docs' shell blocks run in, and the runs of every page.

The README's blocks run first, in a sandbox holding a small orthophoto and a simulated flight; they build
``maps/field``, which the reference pages use as ``maps/NAME`` (a link to it). Every other page then runs in
its own copy of that sandbox, two pages at a time (the machine has 2 cores; each command is one process).
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.windows import Window

from tests.docs.blockrun import (
    PageRun,
    PureCache,
    children_cpu_seconds,
    copy_sandbox,
    run_command,
    run_page,
    runnable_pages,
)
from tests.docs.docskit import ROOT, markdown_files

BIN = Path(sys.executable).parent
# Sandbox imagery: 1400 x 1200 px at 0.3 m (420 x 360 m) near Turku in its UTM zone (the CRS tilegen picks),
# so exactly one default 1400x1200 tile, and room for the simulated camera's footprint at 120 m. The docs'
# example --bbox values lie inside it.
WORLD_SIZE_PX = (1400, 1200)
WORLD_GSD_M = 0.3
WORLD_CENTRE = (22.30, 60.40)
FLIGHT_PHOTOS = 2
README = ROOT / "README.md"
PARALLEL_PAGES = 2


@pytest.fixture(scope="session")
def cli_env(tmp_path_factory: pytest.TempPathFactory, onnx_dir: Path) -> dict[str, str]:
    """Environment for the docs' commands: this venv's console scripts first, caches and config in a temp dir;
    the ONNX models exported once per test cache (``onnx_dir``), as a user who ran ``wildnav models export``
    has them (``tilegen pack`` packs them instead of exporting for a minute)."""
    if not (BIN / "tilegen").is_file() or not (BIN / "wildnav").is_file():
        pytest.skip(f"console scripts not in {BIN}: run `make install` and the tests with .venv/bin/python")
    home = tmp_path_factory.mktemp("docs-home")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("TILEGEN_", "WILDNAV_"))}
    env.update({
        "PATH": f"{BIN}{os.pathsep}{env.get('PATH', '')}",
        "XDG_CACHE_HOME": str(home / "cache"), "XDG_CONFIG_HOME": str(home / "config"),
        "TILEGEN_CACHE_DIR": str(home / "cache" / "tilegen"),
        "COLUMNS": "200", "NO_COLOR": "1", "TERM": "dumb", "PYTHONUNBUFFERED": "1",
        # two pages run at once: one thread each
        "WILDNAV_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
        "WILDNAV_ONNX_DIR": str(onnx_dir),
    })  # fmt: skip
    probe = run_command("python -c 'import tilegen, wildnav; print(tilegen.__file__); print(wildnav.__file__)'",
                        home, env, 60)  # fmt: skip
    where = [Path(p).resolve() for p in probe.output.split()]
    if probe.returncode != 0 or len(where) != 2 or any(ROOT not in p.parents for p in where):
        pytest.skip(f"{BIN} runs another checkout's code ({probe.output.strip()}): run `make install` here")
    return env


def _write_window(src: Path, dst: Path, window: Window) -> None:
    with rasterio.open(src) as ds:
        data = ds.read(window=window)
        with rasterio.open(dst, "w", driver="GTiff", width=data.shape[2], height=data.shape[1], count=data.shape[0],
                           dtype=data.dtype, crs=ds.crs, transform=ds.window_transform(window),
                           compress="deflate") as out:  # fmt: skip
            out.write(data)


@pytest.fixture(scope="session")
def sandbox_base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """What the docs' examples start from: ``ortho.tif``, ``survey/*.tif`` (its west and east halves),
    ``fallback.tif``, ``flight/`` (photos simulated over it, with ``truth.csv``) and ``maps/NAME`` -> ``field``."""
    from wildnav.simulate import simulate_flight
    from wildnav.world import generate_world

    base = tmp_path_factory.mktemp("docs-sandbox")
    ortho = generate_world(base / "ortho.tif", size_px=WORLD_SIZE_PX, gsd_m=WORLD_GSD_M, crs=None,
                           origin_lonlat=WORLD_CENTRE, seed=5)  # fmt: skip
    with rasterio.open(ortho) as ds:
        assert ds.crs.to_epsg() == 32634 and np.isclose(ds.res[0], WORLD_GSD_M)
    (base / "survey").mkdir()
    w, h = WORLD_SIZE_PX
    _write_window(ortho, base / "survey" / "a-west.tif", Window(0, 0, w // 2 + 64, h))
    _write_window(ortho, base / "survey" / "b-east.tif", Window(w // 2 - 64, 0, w - (w // 2 - 64), h))
    shutil.copyfile(ortho, base / "fallback.tif")
    photos = simulate_flight(ortho, base / "flight", count=FLIGHT_PHOTOS, seed=2)
    assert len(photos) == FLIGHT_PHOTOS and (base / "flight" / "truth.csv").is_file()
    (base / "maps").mkdir()
    (base / "maps" / "NAME").symlink_to("field", target_is_directory=True)
    return base


@pytest.fixture(scope="session")
def page_runs(sandbox_base: Path, cli_env: dict[str, str], tmp_path_factory: pytest.TempPathFactory,
              ) -> Iterator[dict[Path, PageRun]]:  # fmt: skip
    """Every page's shell blocks, run: the README's first, then the others in copies of its sandbox."""
    pure = PureCache()
    cpu0, t0 = children_cpu_seconds(), time.monotonic()
    runs = {README: run_page(README, copy_sandbox(sandbox_base, tmp_path_factory.mktemp("docs-README") / "s"),
                             cli_env, pure)}  # fmt: skip
    after_readme = runs[README].sandbox
    pages = [p for p in runnable_pages(markdown_files()) if p != README]

    def one(page: Path) -> PageRun:
        box = copy_sandbox(after_readme, tmp_path_factory.mktemp(f"docs-{page.stem}") / "s")
        return run_page(page, box, cli_env, pure)

    with ThreadPoolExecutor(PARALLEL_PAGES) as pool:
        runs.update(zip(pages, pool.map(one, pages), strict=True))
    yield runs
    ran = [r for pr in runs.values() for r in pr.ran]
    print(f"\ndocs commands: {len(ran)} run in {time.monotonic() - t0:.1f} s wall, "
          f"{children_cpu_seconds() - cpu0:.1f} CPU s; slowest:")
    for r in sorted(ran, key=lambda r: -r.seconds)[:10]:
        print(f"  {r.seconds:5.1f} s  {r.where}  {r.cmd}")
