"""Project-wide test set-up: no network beyond loopback, the optional real data in ../shared/data, and the small
synthetic world and SIFT map that tests/scale and tests/mavlink share (built once per session, tests/worldkit.py)."""

from __future__ import annotations

import ipaddress
import os
import socket
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest

from tests.worldkit import assert_unchanged, build_sift_map, copy_map, make_world, tree_state

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("WILDNAV_SHARED_DATA", ROOT.parent / "shared" / "data"))

_real_connect = socket.socket.connect

#: Every process started by this test session inherits this environment variable, orphans included.
SESSION_ENV = "WILDNAV_TEST_SESSION"
LEAK_GRACE_S = 10.0


def _is_loopback(address: object) -> bool:
    if not isinstance(address, tuple) or not address:
        return True  # AF_UNIX and friends
    host = str(address[0])
    if host in {"localhost", ""}:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name other than localhost: would need DNS, refuse


def _guarded_connect(self: socket.socket, address: object) -> None:
    if self.family in (socket.AF_INET, socket.AF_INET6) and not _is_loopback(address):
        raise ConnectionRefusedError(f"tests may only connect to loopback, not {address!r}")
    return _real_connect(self, address)


@pytest.fixture(autouse=True, scope="session")
def _loopback_only():
    """Tests never touch the network: only 127.0.0.0/8 and ::1 are reachable."""
    socket.socket.connect = _guarded_connect  # type: ignore[method-assign]
    yield
    socket.socket.connect = _real_connect  # type: ignore[method-assign]


def _session_processes(marker: str) -> list[psutil.Process]:
    """Live processes whose environment carries this session's marker: not this one, not zombies, and not this
    process's own multiprocessing resource tracker (it exits when this process does: it reads a pipe we hold)."""
    found = []
    for proc in psutil.process_iter():
        if proc.pid == os.getpid():
            continue
        try:
            if proc.status() == psutil.STATUS_ZOMBIE or proc.environ().get(SESSION_ENV) != marker:
                continue
            if proc.ppid() == os.getpid() and "multiprocessing.resource_tracker" in " ".join(proc.cmdline()):
                continue
            found.append(proc)
        except (psutil.Error, OSError):
            continue
    return found


@pytest.fixture(autouse=True, scope="session")
def _no_leaked_processes():
    """After the suite, no process a test started (worker pools, servers, CLI subprocesses) is alive."""
    marker = uuid.uuid4().hex
    os.environ[SESSION_ENV] = marker
    yield
    deadline = time.monotonic() + LEAK_GRACE_S
    while (left := _session_processes(marker)) and time.monotonic() < deadline:
        time.sleep(0.2)
    for proc in left:
        proc.kill()
    described = []
    for p in left:
        try:
            described.append(f"{p.pid} {' '.join(p.cmdline())[:160]}")
        except psutil.Error:
            described.append(str(p.pid))
    assert not left, "processes started by the tests are still alive: " + "; ".join(described)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (real orthophotos and photos); the test is skipped when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not present at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def shared_rasters(shared_data: Path) -> list[Path]:
    """The real GeoTIFF orthophotos in ``../shared/data/rasters``."""
    rasters = sorted((shared_data / "rasters").glob("*.tif"))
    if not rasters:
        pytest.skip("no rasters in ../shared/data/rasters")
    return rasters


@pytest.fixture(scope="session")
def small_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 960 x 720 px synthetic world at 0.5 m/px (seed 4): tests/scale and tests/mavlink fly over it."""
    return make_world(tmp_path_factory.mktemp("small_world") / "world.tif")


@pytest.fixture(scope="session")
def small_world_map(small_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Its real map ``map``: 20 tiles of 320x240 px with SIFT caches and a tile index, built once by ``tilegen
    build --features sift``. Shared, so never changed (checked when the session ends): a test that changes a map
    takes ``small_world_map_copy``."""
    out = build_sift_map(small_world, tmp_path_factory.mktemp("small_world_map") / "map")
    before = tree_state(out)
    yield out
    assert_unchanged(out, before, "small_world_map_copy")


@pytest.fixture()
def small_world_map_copy(small_world_map: Path, tmp_path: Path) -> Path:
    """A private copy of ``small_world_map`` (same name, mtimes kept, so its tile index stays fresh)."""
    return copy_map(small_world_map, tmp_path / "maps" / small_world_map.name)


@pytest.fixture(scope="session")
def onnx_dir(request: pytest.FixtureRequest) -> Path:
    """ALIKED-n16 and its LightGlue exported by ``wildnav models export`` (about a minute on 2 cores the first
    time; later sessions find them up to date)."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from wildnav.features.onnx_export import export_models

    out = Path(request.config.cache.mkdir("wildnav-onnx-models"))
    export_models(out)
    return out


@pytest.fixture(scope="session")
def disk_onnx_dir(onnx_dir: Path) -> Path:
    """DISK's U-Net and its LightGlue exported into the same folder as ``onnx_dir`` (about a minute more the first
    time); skipped where the DISK weights are absent."""
    from wildnav.features.onnx_export import export_models
    from wildnav.features.weights import find_weights

    missing = [k for k in ("disk-depth", "disk_lightglue") if find_weights(k) is None]
    if missing:
        pytest.skip(f"DISK weights not present: {', '.join(missing)}")
    export_models(onnx_dir, variants=("disk-depth",))
    return onnx_dir
