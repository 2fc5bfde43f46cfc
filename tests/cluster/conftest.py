"""Fixtures for the dask cluster tests: one real LocalCluster (2 worker processes) shared by the module,
a small synthetic GeoTIFF and a loopback XYZ tile server that records its peak concurrency."""

from __future__ import annotations

import io
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
import rasterio
from PIL import Image
from rasterio.transform import from_origin

# Short semaphore lease timeouts so that leases held by a killed worker come back within seconds.
CLUSTER_CONFIG = {
    "distributed.scheduler.locks.lease-timeout": "4s",
    "distributed.scheduler.locks.lease-validation-interval": "1s",
    "distributed.scheduler.worker-ttl": "20s",
}


@pytest.fixture(scope="module")
def dask_cluster() -> Iterator[object]:
    """A real LocalCluster: 2 worker processes (with nannies), 1 thread each, small memory; one per module."""
    distributed = pytest.importorskip("distributed")
    import dask

    with dask.config.set(CLUSTER_CONFIG):
        cluster = distributed.LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            memory_limit="1GiB",
            dashboard_address=None,
        )
        try:
            yield cluster
        finally:
            cluster.close()


@pytest.fixture(scope="module")
def scheduler_address(dask_cluster: object) -> str:
    return dask_cluster.scheduler_address  # type: ignore[attr-defined]


def write_texture_raster(path: Path, width: int, height: int, *, crs: str = "EPSG:32635", gsd: float = 0.5) -> Path:
    """A textured RGB GeoTIFF (deterministic) with a nodata corner, north-up in ``crs``."""
    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[0:height, 0:width]
    base = (np.sin(xx / 17.0) * np.cos(yy / 23.0) * 60 + 128).astype(np.float32)
    noise = rng.normal(0, 25, size=(3, height, width)).astype(np.float32)
    rgb = np.clip(base[None] + noise, 1, 255).astype(np.uint8)
    rgb[:, : height // 5, : width // 5] = 0  # nodata corner
    transform = from_origin(500_000.0, 6_700_000.0, gsd, gsd)
    profile = {
        "driver": "GTiff",
        "width": width,
        "height": height,
        "count": 3,
        "dtype": "uint8",
        "crs": crs,
        "transform": transform,
        "nodata": 0,
        "tiled": True,
        "blockxsize": 256,
        "blockysize": 256,
    }
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(rgb)
    return path


@pytest.fixture(scope="session")
def texture_raster(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """1600 x 1200 px at 0.5 m in UTM 35N: 72 output tiles of 256 x 200 px at overlap 0.25."""
    return write_texture_raster(tmp_path_factory.mktemp("raster") / "texture.tif", 1600, 1200)


@dataclass
class TileServer:
    """A loopback XYZ server: every tile is a PNG whose pixels encode z/x/y; records peak concurrency."""

    delay_s: float = 0.05
    requests: int = 0
    in_flight: int = 0
    peak: int = 0
    user_agents: set[str] = field(default_factory=set)
    lock: threading.Lock = field(default_factory=threading.Lock)
    httpd: ThreadingHTTPServer | None = None

    @property
    def url(self) -> str:
        assert self.httpd is not None
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}/{{z}}/{{x}}/{{y}}.png"

    def reset(self) -> None:
        with self.lock:
            self.requests = self.in_flight = self.peak = 0
            self.user_agents.clear()


def _tile_png(z: int, x: int, y: int) -> bytes:
    img = np.zeros((256, 256, 3), np.uint8)
    img[..., 0] = (x * 37 + np.arange(256)[None, :]) % 251 + 1
    img[..., 1] = (y * 53 + np.arange(256)[:, None]) % 251 + 1
    img[..., 2] = (z * 11 + x + y) % 251 + 1
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


@pytest.fixture(scope="session")
def tile_server() -> Iterator[TileServer]:
    state = TileServer()

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

        def do_GET(self) -> None:
            with state.lock:
                state.requests += 1
                state.in_flight += 1
                state.peak = max(state.peak, state.in_flight)
                state.user_agents.add(self.headers.get("User-Agent", ""))
            try:
                time.sleep(state.delay_s)
                parts = self.path.strip("/").split("?")[0].removesuffix(".png").split("/")
                try:
                    z, x, y = (int(p) for p in parts[-3:])
                except ValueError:
                    self.send_error(404)
                    return
                body = _tile_png(z, x, y)
                self.send_response(200)
                self.send_header("Content-Type", "image/png")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
            finally:
                with state.lock:
                    state.in_flight -= 1

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    httpd.daemon_threads = True
    state.httpd = httpd
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield state
    finally:
        httpd.shutdown()
        httpd.server_close()


@pytest.fixture(scope="session")
def small_raster(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """600 x 500 px at 0.5 m in UTM 35N: 9 output tiles of 256 x 200 px at overlap 0.25."""
    return write_texture_raster(tmp_path_factory.mktemp("small") / "small.tif", 600, 500)
