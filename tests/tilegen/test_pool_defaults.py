"""`tilegen build --features aliked` as the README shows it: default --workers (the CPU count), as a subprocess.

The workers are spawned (a forked child of a parent that ran torch deadlocks), die with their parent, and give
the same map as ``--workers 1``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

from tests.tilegen.tgkit import make_raster
from wildnav.mapformat import MapFolder, sha256_file

TILE = "400x300"
FEATURES = ("--features", "aliked")


@pytest.fixture(scope="module")
def raster(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A textured UTM raster of 2x2 tiles of 400x300 px (overlap 0.25)."""
    path = tmp_path_factory.mktemp("pool") / "ortho.tif"
    make_raster(path, "EPSG:32635", (27.0, 60.4), (700, 525), 0.5, seed=4)
    return path


def _tilegen(*args: str) -> list[str]:
    return [sys.executable, "-m", "tilegen", "-q", "build", *args]


def _run(cmd: list[str], timeout: float, **env: str) -> subprocess.CompletedProcess[str]:
    full_env = {**os.environ, **env}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=full_env)


def _tile_hashes(map_dir: Path) -> dict[str, str]:
    return {p.name: sha256_file(p) for p in sorted((map_dir / "tiles").glob("*.tif"))}


def _cache_arrays(map_dir: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for p in sorted((map_dir / "features" / "aliked").glob("*.npz")):
        with np.load(p) as z:
            out[p.stem] = {k: z[k] for k in ("keypoints", "scores", "descriptors")}
    return out


def _records(map_dir: Path) -> list[dict]:
    return json.loads((map_dir / "map.json").read_text())["tiles"]


@pytest.fixture(scope="module")
def serial_map(raster: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The reference: ``--workers 1`` with one torch thread (what each pool worker gets on 2 cores)."""
    out = tmp_path_factory.mktemp("serial") / "map"
    r = _run(_tilegen("-s", str(raster), "-o", str(out), "--tile-size", TILE, *FEATURES, "--workers", "1"),
             180, WILDNAV_NUM_THREADS="1")  # fmt: skip
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.slow
def test_default_workers_with_features_completes_like_serial(raster: Path, serial_map: Path, tmp_path: Path) -> None:
    out = tmp_path / "map"
    env = {k: v for k, v in os.environ.items() if k != "WILDNAV_NUM_THREADS"}
    r = subprocess.run(_tilegen("-s", str(raster), "-o", str(out), "--tile-size", TILE, *FEATURES),
                       capture_output=True, text=True, timeout=180, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr
    ref = _tile_hashes(serial_map)
    assert len(ref) == 4 and _tile_hashes(out) == ref
    assert _records(out) == _records(serial_map)
    got, want = _cache_arrays(out), _cache_arrays(serial_map)
    assert got.keys() == want.keys()
    for tid in want:  # the default pool has one worker per core, each on one torch thread, like the reference
        for k in want[tid]:
            np.testing.assert_array_equal(got[tid][k], want[tid][k], err_msg=f"{tid} {k}")
    assert MapFolder(out).load().complete


@pytest.mark.slow
def test_killed_pool_build_leaves_no_worker_and_resumes(raster: Path, serial_map: Path, tmp_path: Path) -> None:
    out = tmp_path / "map"
    cmd = _tilegen("-s", str(raster), "-o", str(out), "--tile-size", TILE, *FEATURES, "--workers", "2")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parent = psutil.Process(proc.pid)
    deadline = time.monotonic() + 120
    workers: list[psutil.Process] = []
    while time.monotonic() < deadline:  # kill once the pool is working: a tile written, 2 workers alive
        workers = [p for p in parent.children(recursive=True) if "resource_tracker" not in " ".join(p.cmdline())]
        written = list((out / "tiles").glob("r*.tif")) if (out / "tiles").is_dir() else []
        if len(workers) >= 2 and written:
            break
        time.sleep(0.05)
    assert len(workers) >= 2, "the pool never started"
    everyone = parent.children(recursive=True)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    _gone, alive = psutil.wait_procs(everyone, timeout=10)
    assert not alive, f"processes of the killed build still alive 10 s later: {alive}"
    m = MapFolder(out).load()
    assert not m.complete and m.missing

    resumed = _run(cmd, 180)
    assert resumed.returncode == 0, resumed.stderr
    assert _tile_hashes(out) == _tile_hashes(serial_map)
    assert MapFolder(out).load().complete


def test_worker_exits_when_its_parent_dies(tmp_path: Path) -> None:
    """`wildnav.procs.die_with_parent`: a grandchild whose parent is SIGKILLed exits within seconds."""
    script = (
        "import os, sys, time\n"
        "from wildnav.procs import pool_context, die_with_parent\n"
        "def child(ppid):\n"
        "    die_with_parent(ppid)\n"
        "    time.sleep(600)\n"
        "if __name__ == '__main__':\n"
        "    p = pool_context().Process(target=child, args=(os.getpid(),))\n"
        "    p.start()\n"
        "    print(p.pid, flush=True)\n"
        "    time.sleep(600)\n"
    )
    path = tmp_path / "parent.py"
    path.write_text(script)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.Popen([sys.executable, str(path)], stdout=subprocess.PIPE, text=True, env=env)
    child = psutil.Process(int(proc.stdout.readline()))
    time.sleep(1.0)  # let the child arm its watch
    assert child.is_running()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    proc.stdout.close()
    _gone, alive = psutil.wait_procs([child], timeout=5)
    assert not alive
