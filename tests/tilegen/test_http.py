"""The tile HTTP client on its own: injectable limiter, Retry-After forms, cache layout, body checks."""

from __future__ import annotations

import email.utils
import threading
import time
from pathlib import Path

import pytest
import requests

import tilegen
from tests.tilegen.tgkit import TileServer
from tilegen.http import (
    FatalSourceError,
    FetchConfig,
    TileClient,
    TileFetchError,
    _retry_after,
    decode_tile,
    host_limiter,
    set_host_limiter,
    set_limiter_factory,
)


class CountingLimiter:
    """A limiter speaking acquire/release (like distributed.Semaphore) that records its peak holders."""

    def __init__(self, n: int) -> None:
        self.sem = threading.BoundedSemaphore(n)
        self.lock = threading.Lock()
        self.held = self.peak = self.acquired = 0

    def acquire(self) -> bool:
        self.sem.acquire()
        with self.lock:
            self.held += 1
            self.acquired += 1
            self.peak = max(self.peak, self.held)
        return True

    def release(self) -> None:
        with self.lock:
            self.held -= 1
        self.sem.release()


def _client(ts: TileServer, tmp_path: Path, **kw: object) -> TileClient:
    cfg = FetchConfig(cache_dir=str(tmp_path / "cache"), backoff=0.01, retries=2, timeout=10.0, **kw)  # type: ignore[arg-type]
    return TileClient("loop", cfg, host=f"127.0.0.1:{ts.port}")


def _url(ts: TileServer, z: int, x: int, y: int) -> str:
    return ts.url.replace("{z}", str(z)).replace("{x}", str(x)).replace("{y}", str(y))


def test_injected_limiter_is_used_and_caps(tile_server: TileServer, tmp_path: Path) -> None:
    tile_server.delay = 0.05
    lim = CountingLimiter(1)
    client = _client(tile_server, tmp_path)
    client._limiter = lim
    threads = [threading.Thread(target=client.get, args=(_url(tile_server, 5, i, 3), 5, i, 3)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert lim.acquired == 6 and lim.peak == 1 and tile_server.max_in_flight == 1
    assert (tmp_path / "cache" / "loop" / "5" / "0" / "3").is_file()  # <cache>/<provider>/<z>/<x>/<y>


def test_host_limiter_registry_and_factory() -> None:
    lim = CountingLimiter(3)
    set_host_limiter("example.invalid:1", lim)
    assert host_limiter("example.invalid:1", 2) is lim
    made: list[tuple[str, int]] = []

    def factory(host: str, n: int) -> CountingLimiter:
        made.append((host, n))
        return CountingLimiter(n)

    try:
        set_limiter_factory(factory)
        assert isinstance(host_limiter("other.invalid:1", 4), CountingLimiter) and made == [("other.invalid:1", 4)]
    finally:
        set_limiter_factory(None)
    assert isinstance(host_limiter("third.invalid:1", 2), type(threading.BoundedSemaphore(1)))


def test_retry_after_forms() -> None:
    r = requests.Response()
    r.headers["Retry-After"] = "7"
    assert _retry_after(r) == 7.0
    r.headers["Retry-After"] = email.utils.formatdate(time.time() + 30, usegmt=True)
    assert 25 <= (_retry_after(r) or 0) <= 31
    r.headers["Retry-After"] = "soon"
    assert _retry_after(r) is None


def test_body_checks() -> None:
    with pytest.raises(ValueError, match="HTML"):
        decode_tile(b"<!DOCTYPE html><html></html>", "text/html")
    with pytest.raises(ValueError, match="empty"):
        decode_tile(b"")
    png = TileServer.tile_png(1, 2, 3)
    with pytest.raises(ValueError, match="undecodable"):
        decode_tile(png[: len(png) // 2])
    assert decode_tile(png).getpixel((5, 5)) == (2, 3, 10, 255)


def test_fatal_and_exhausted(tile_server: TileServer, tmp_path: Path) -> None:
    client = _client(tile_server, tmp_path)
    tile_server.always = "403"
    with pytest.raises(FatalSourceError, match="403"):
        client.get(_url(tile_server, 4, 1, 1), 4, 1, 1)
    tile_server.always = "500"
    with pytest.raises(TileFetchError, match="after 3 tries"):
        client.get(_url(tile_server, 4, 1, 2), 4, 1, 2)
    assert not (tmp_path / "cache" / "loop" / "4" / "1" / "2").exists()


def test_offline_and_user_agent(tile_server: TileServer, tmp_path: Path) -> None:
    client = _client(tile_server, tmp_path, user_agent="tilegen-test/1 (+mailto:ops@example.org)")
    assert client.get(_url(tile_server, 6, 1, 1), 6, 1, 1).status == "ok"
    assert tile_server.requests[-1]["ua"] == "tilegen-test/1 (+mailto:ops@example.org)"
    offline = _client(tile_server, tmp_path, offline=True)
    n = len(tile_server.requests)
    assert offline.get(_url(tile_server, 6, 1, 1), 6, 1, 1).from_cache
    with pytest.raises(TileFetchError, match="offline"):
        offline.get(_url(tile_server, 6, 1, 2), 6, 1, 2)
    assert len(tile_server.requests) == n
    # a corrupt cache entry is dropped and refetched
    (tmp_path / "cache" / "loop" / "6" / "1" / "1").write_bytes(b"\x89PNG broken")
    assert client.get(_url(tile_server, 6, 1, 1), 6, 1, 1).status == "ok" and len(tile_server.requests) == n + 1
    assert tilegen.USER_AGENT.startswith("tilegen/") and "+http" in tilegen.USER_AGENT
