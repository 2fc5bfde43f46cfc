"""Helpers for the tilegen tests: synthetic GeoTIFFs and a loopback XYZ tile server with fault injection."""

from __future__ import annotations

import io
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import rasterio
from PIL import Image
from pyproj import CRS
from rasterio.transform import from_origin

from wildnav.geo import from_lonlat

SHARED_RASTERS = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "rasters"
MARKER = (255, 0, 255)


# ----------------------------------------------------------------------------------------------- rasters
@dataclass
class SyntheticRaster:
    path: Path
    crs: str
    transform: rasterio.Affine
    width: int
    height: int
    marker_px: tuple[float, float]  # centre of the marker block, source pixel coords (x, y)


def make_raster(
    path: Path,
    crs: str,
    centre_lonlat: tuple[float, float],
    size: tuple[int, int] = (400, 300),
    res: float | tuple[float, float] = 1.0,
    *,
    nodata_block: bool = False,
    alpha: bool = False,
    marker: tuple[int, int] | None = None,
    seed: int = 0,
) -> SyntheticRaster:
    """A textured RGB GeoTIFF centred on ``centre_lonlat`` in ``crs`` with an optional 6x6 px marker."""
    width, height = size
    rx, ry = (res, res) if isinstance(res, float | int) else res
    cx, cy = from_lonlat(crs, *centre_lonlat)
    transform = from_origin(float(cx) - width * rx / 2, float(cy) + height * ry / 2, rx, ry)
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width]
    base = np.stack([(xx * 3) % 200, (yy * 5) % 200, ((xx + yy) * 2) % 200]).astype(np.int16) + 20
    img = np.clip(base // 2 + rng.integers(0, 30, base.shape), 1, 170).astype(np.uint8)  # the marker stays unique
    mx, my = marker if marker is not None else (width // 3, height // 3)
    img[:, my : my + 6, mx : mx + 6] = np.array(MARKER, np.uint8)[:, None, None]
    valid = np.ones((height, width), bool)
    if nodata_block:
        valid[: height // 3, width // 2 :] = False
    profile = {
        "driver": "GTiff", "width": width, "height": height, "dtype": "uint8", "crs": CRS.from_user_input(crs),
        "transform": transform, "compress": "deflate",
    }  # fmt: skip
    if alpha:
        profile["count"] = 4
        data = np.concatenate([img, np.where(valid, 255, 0)[None].astype(np.uint8)])
    else:
        profile["count"] = 3
        img[:, ~valid] = 0
        data = img
        if nodata_block:
            profile["nodata"] = 0
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(data)
    return SyntheticRaster(path, crs, transform, width, height, (mx + 3.0, my + 3.0))


# ----------------------------------------------------------------------------------------------- tile server
@dataclass
class TileServer:
    """A loopback XYZ server whose tiles encode z/x/y: R = x % 256, G = y % 256, B = 10 * z % 256."""

    host: str = "127.0.0.1"
    port: int = 0
    requests: list[dict[str, object]] = field(default_factory=list)
    faults: dict[tuple[int, int, int], list[str]] = field(default_factory=lambda: defaultdict(list))
    always: str = ""  # a fault applied to every request, e.g. "403"
    delay: float = 0.0
    hang_s: float = 3.0
    in_flight: int = 0
    max_in_flight: int = 0
    placeholder: bytes = b""
    lock: threading.Lock = field(default_factory=threading.Lock)
    server: ThreadingHTTPServer | None = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/tiles/{{z}}/{{x}}/{{y}}.png"

    @staticmethod
    def tile_png(z: int, x: int, y: int) -> bytes:
        img = Image.new("RGB", (256, 256), (x % 256, y % 256, (10 * z) % 256))
        buf = io.BytesIO()
        img.save(buf, format="PNG")
        return buf.getvalue()

    def reset(self) -> None:
        with self.lock:
            self.requests.clear()
            self.faults.clear()
            self.max_in_flight = 0
            self.always = ""

    def stop(self) -> None:
        if self.server is not None:
            self.server.shutdown()
            self.server.server_close()
            self.server = None


def _wms_tile(path: str) -> tuple[int, int, int]:
    """The XYZ tile a WMS GetMap request in EPSG:3857 asks for (the tests' WMS serves the same pixels)."""
    import math
    from urllib.parse import parse_qsl, urlsplit

    import mercantile

    q = {k.lower(): v for k, v in parse_qsl(urlsplit(path).query)}
    left, bottom, right, top = (float(v) for v in q["bbox"].split(","))
    z = round(math.log2(2 * 20037508.342789244 / (right - left)))
    lon, lat = mercantile.lnglat((left + right) / 2, (bottom + top) / 2)
    t = mercantile.tile(lon, lat, z)
    return z, t.x, t.y


def _handler(ts: TileServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, *args: object) -> None:
            pass

        def _send(self, status: int, body: bytes = b"", ctype: str = "image/png", headers: dict | None = None,
                  length: int | None = None) -> None:  # fmt: skip
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body) if length is None else length))
            for k, v in (headers or {}).items():
                self.send_header(k, v)
            self._leave()  # before the client can have the whole response (and start its next request)
            self.end_headers()
            if body:
                self.wfile.write(body)

        def _leave(self) -> None:
            if getattr(self, "_counted", False):
                self._counted = False
                with ts.lock:
                    ts.in_flight -= 1

        def do_GET(self) -> None:
            with ts.lock:
                ts.in_flight += 1
                ts.max_in_flight = max(ts.max_in_flight, ts.in_flight)
            self._counted = True
            try:
                self._serve()
            finally:
                self._leave()

        def _serve(self) -> None:
            parts = self.path.split("?")[0].strip("/").split("/")
            try:
                if parts[0] == "wms":
                    z, x, y = _wms_tile(self.path)
                else:
                    z, x, y = int(parts[1]), int(parts[2]), int(parts[3].split(".")[0])
            except (IndexError, ValueError, KeyError):
                self._send(400, b"bad path", "text/plain")
                return
            with ts.lock:
                fault = ts.always or (ts.faults[(z, x, y)].pop(0) if ts.faults.get((z, x, y)) else "")
                ts.requests.append({"path": self.path, "ua": self.headers.get("User-Agent"), "t": time.monotonic(),
                                    "zxy": (z, x, y), "fault": fault,
                                    "cache_control": self.headers.get("Cache-Control")})  # fmt: skip
            if ts.delay:
                time.sleep(ts.delay)
            body = ts.tile_png(z, x, y)
            if fault == "403":
                self._send(403, b"<html>forbidden</html>", "text/html")
            elif fault == "429":
                self._send(429, b"slow down", "text/plain", {"Retry-After": "1"})
            elif fault == "503":
                self._send(503, b"busy", "text/plain")
            elif fault == "500":
                self._send(500, b"oops", "text/plain")
            elif fault == "404":
                self._send(404, b"", "text/plain")
            elif fault == "204":
                self._send(204)
            elif fault == "hang":
                time.sleep(ts.hang_s)
                self._send(200, body)
            elif fault == "truncated":
                self._send(200, body[: len(body) // 2], length=len(body))
                self.close_connection = True
            elif fault == "html":
                self._send(200, b"<!DOCTYPE html><html><body>error</body></html>", "text/html")
            elif fault == "empty":
                self._send(200, b"")
            elif fault == "placeholder":
                self._send(200, ts.placeholder)
            else:
                self._send(200, body)

    return Handler


def start_server(ts: TileServer) -> TileServer:
    srv = ThreadingHTTPServer((ts.host, ts.port), _handler(ts))
    srv.daemon_threads = True
    ts.server = srv
    ts.port = srv.server_address[1]
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return ts


