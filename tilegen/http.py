"""A polite HTTP tile client with an atomic on-disk cache.

One ``requests.Session`` per process, timeouts, a per-host concurrency limit (default 2 connections), a
stable identifying User-Agent, retries with exponential back-off and jitter, ``Retry-After`` honoured on
429/503, 404/204 as holes (cached too, so a second run makes no request), HTML or empty 200 bodies and
undecodable images rejected, known placeholder images treated as holes.

The cache lives under ``<cache_dir>/<provider>/<z>/<x>/<y>`` (a hole is an empty ``<y>.hole`` file);
``offline`` reads only the cache. The concurrency limiter is injectable: anything with
``acquire()``/``release()`` or a context manager (e.g. ``distributed.Semaphore``) can be installed for a
host with :func:`set_host_limiter`.
"""

from __future__ import annotations

import email.utils
import hashlib
import io
import logging
import os
import random
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import requests
from PIL import Image

import tilegen
from tilegen.sources import _redact
from wildnav.atomic import write_bytes_atomic
from wildnav.errors import SourceError

log = logging.getLogger(__name__)

DEFAULT_CACHE_DIR = Path(
    os.environ.get("TILEGEN_CACHE_DIR") or Path(os.environ.get("XDG_CACHE_HOME") or "~/.cache") / "tilegen"
).expanduser()
RETRY_STATUSES = {429, 500, 502, 503, 504}
HOLE_STATUSES = {404, 204}
FATAL_STATUSES = {401, 403}


class Limiter(Protocol):
    def acquire(self, *args: Any, **kwargs: Any) -> Any: ...
    def release(self, *args: Any, **kwargs: Any) -> Any: ...


class FatalSourceError(SourceError):
    """A source refuses us outright (401/403): stop the whole build, retrying will not help."""

    fatal = True


class TileFetchError(SourceError):
    """One source tile could not be fetched after every retry (the output tile stays missing)."""

    fatal = False


@dataclass(frozen=True)
class FetchConfig:
    """Picklable HTTP/cache settings carried by every task."""

    cache_dir: str | None = str(DEFAULT_CACHE_DIR)
    offline: bool = False
    user_agent: str = tilegen.USER_AGENT
    timeout: float = 20.0
    retries: int = 5
    backoff: float = 0.5
    max_backoff: float = 30.0
    max_retry_after: float = 120.0
    max_connections: int | None = None  # per host; None: the provider's value (default 2)


@dataclass
class Fetched:
    """One source tile: decoded RGBA image or a hole."""

    status: str  # "ok" or "hole"
    image: Image.Image | None
    from_cache: bool


# --------------------------------------------------------------------------------- limiters (per process)
_LIMITERS: dict[str, Any] = {}
_LIMITERS_LOCK = threading.Lock()


def _default_factory(host: str, limit: int) -> Any:
    return threading.BoundedSemaphore(max(1, limit))


_FACTORY: Any = _default_factory


def set_limiter_factory(factory: Any) -> None:
    """Make new host limiters with ``factory(host, limit)`` (e.g. a cluster-wide ``distributed.Semaphore``).

    Limiters already made in this process are dropped, so the next request uses the new factory.
    """
    global _FACTORY
    with _LIMITERS_LOCK:
        _FACTORY = factory or _default_factory
        _LIMITERS.clear()


def set_host_limiter(host: str, limiter: Any) -> None:
    """Use ``limiter`` (acquire/release or context manager) for every request to ``host`` in this process."""
    with _LIMITERS_LOCK:
        _LIMITERS[host] = limiter


def install_process_limiters(limits: dict[str, Any]) -> None:
    """Install several host limiters at once (a process-pool initializer)."""
    for host, lim in limits.items():
        set_host_limiter(host, lim)


def host_limiter(host: str, default_max: int) -> Any:
    """The limiter for ``host``: an installed one, else one from the factory (a ``BoundedSemaphore``)."""
    with _LIMITERS_LOCK:
        lim = _LIMITERS.get(host)
        if lim is None:
            lim = _LIMITERS[host] = _FACTORY(host, max(1, default_max))
        return lim


class _Hold:
    """Hold a limiter for a block, whichever protocol it speaks."""

    def __init__(self, limiter: Any) -> None:
        self.limiter = limiter

    def __enter__(self) -> None:
        self.limiter.acquire()

    def __exit__(self, *exc: object) -> None:
        self.limiter.release()


# --------------------------------------------------------------------------------- sessions (per process)
_SESSIONS: dict[tuple[int, str], requests.Session] = {}
_SESSION_LOCK = threading.Lock()


def session_for(user_agent: str, pool: int = 4) -> requests.Session:
    """This process's shared session for ``user_agent`` (keyed by pid: never shared across a fork)."""
    key = (os.getpid(), user_agent)
    with _SESSION_LOCK:
        s = _SESSIONS.get(key)
        if s is None:
            s = requests.Session()
            s.headers.update({"User-Agent": user_agent, "Accept": "image/*"})
            adapter = requests.adapters.HTTPAdapter(pool_connections=pool, pool_maxsize=pool, max_retries=0)
            s.mount("http://", adapter)
            s.mount("https://", adapter)
            _SESSIONS[key] = s
        return s


# --------------------------------------------------------------------------------- cache
class TileCache:
    """Source tiles on disk: ``<root>/<provider>/<z>/<x>/<y>``; holes as ``<y>.hole``."""

    def __init__(self, root: str | Path, provider: str) -> None:
        self.dir = Path(root).expanduser() / provider

    def path(self, z: int, x: int, y: int) -> Path:
        return self.dir / str(z) / str(x) / str(y)

    def get(self, z: int, x: int, y: int) -> bytes | str | None:
        """Cached bytes, the string ``"hole"``, or None when not cached."""
        p = self.path(z, x, y)
        if p.with_name(f"{y}.hole").is_file():
            return "hole"
        try:
            return p.read_bytes()
        except FileNotFoundError:
            return None

    def put(self, z: int, x: int, y: int, data: bytes) -> None:
        write_bytes_atomic(self.path(z, x, y), data)

    def put_hole(self, z: int, x: int, y: int) -> None:
        write_bytes_atomic(self.path(z, x, y).with_name(f"{y}.hole"), b"")

    def drop(self, z: int, x: int, y: int) -> None:
        self.path(z, x, y).unlink(missing_ok=True)


# --------------------------------------------------------------------------------- decoding / checks
def decode_tile(data: bytes, content_type: str = "") -> Image.Image:
    """Decode an image body to RGBA; raise ValueError for HTML, empty or truncated bodies."""
    if not data:
        raise ValueError("empty body")
    head = data[:256].lstrip().lower()
    if "html" in content_type.lower() or head.startswith((b"<!doctype", b"<html", b"<?xml", b"<")):
        raise ValueError("server sent an HTML/XML page instead of an image")
    try:
        img = Image.open(io.BytesIO(data))
        img.load()
    except Exception as exc:  # PIL raises many types for broken data
        raise ValueError(f"undecodable image ({exc})") from exc
    return img.convert("RGBA")


def _retry_after(resp: requests.Response) -> float | None:
    value = resp.headers.get("Retry-After")
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        return max(0.0, when.timestamp() - time.time())


class TileClient:
    """Fetch source tiles of one source through the cache and the host limiter."""

    def __init__(
        self,
        cache_name: str,
        config: FetchConfig,
        *,
        host: str,
        max_connections: int = 2,
        placeholder_sha256: tuple[str, ...] = (),
        limiter: Any = None,
        session: requests.Session | None = None,
    ) -> None:
        self.config = config
        self.cache = TileCache(config.cache_dir, cache_name) if config.cache_dir else None
        self.host = host
        self.cap = config.max_connections or max_connections
        self._limiter = limiter
        self.session = session or session_for(config.user_agent, pool=max(2, self.cap))
        self.placeholders = set(placeholder_sha256)
        self.requests_made = 0

    @property
    def limiter(self) -> Any:
        """The injected limiter, else this process's limiter for the host (looked up late: fork-safe)."""
        return self._limiter if self._limiter is not None else host_limiter(self.host, self.cap)

    def get(self, url: str, z: int, x: int, y: int) -> Fetched:
        """The tile ``z/x/y`` from the cache, else from ``url``."""
        if self.cache is not None:
            cached = self.cache.get(z, x, y)
            if cached == "hole":
                return Fetched("hole", None, True)
            if isinstance(cached, bytes):
                try:
                    return self._accept(cached, "", from_cache=True)
                except ValueError:
                    log.warning("dropping corrupt cached tile %s/%s/%s", z, x, y)
                    self.cache.drop(z, x, y)
        if self.config.offline:
            raise TileFetchError(f"tile {z}/{x}/{y} is not in the cache and --offline is set")
        return self._download(url, z, x, y)

    def _accept(self, data: bytes, content_type: str, *, from_cache: bool) -> Fetched:
        if self.placeholders and hashlib.sha256(data).hexdigest() in self.placeholders:
            return Fetched("hole", None, from_cache)
        return Fetched("ok", decode_tile(data, content_type), from_cache)

    def _sleep_for(self, attempt: int) -> float:
        base = min(self.config.max_backoff, self.config.backoff * (2**attempt))
        return base + random.uniform(0, base)

    def _download(self, url: str, z: int, x: int, y: int) -> Fetched:
        cfg = self.config
        last = ""
        for attempt in range(cfg.retries + 1):
            wait_s: float | None = None
            try:
                with _Hold(self.limiter):
                    self.requests_made += 1
                    resp = self.session.get(url, timeout=cfg.timeout)
                    body = resp.content
            except requests.RequestException as exc:
                last = f"{type(exc).__name__}: {exc}"
            else:
                status = resp.status_code
                if status in HOLE_STATUSES:
                    if self.cache is not None:
                        self.cache.put_hole(z, x, y)
                    return Fetched("hole", None, False)
                if status in FATAL_STATUSES:
                    raise FatalSourceError(
                        f"{self.host} answered {status} {resp.reason} for {_short(url)}: access refused "
                        "(check the URL, your key, or the provider's terms)"
                    )
                if status == 200:
                    try:
                        fetched = self._accept(body, resp.headers.get("Content-Type", ""), from_cache=False)
                    except ValueError as exc:
                        last = f"bad body for {_short(url)}: {exc}"
                    else:
                        if self.cache is not None:
                            if fetched.status == "hole":
                                self.cache.put_hole(z, x, y)
                            else:
                                self.cache.put(z, x, y, body)
                        return fetched
                elif status in RETRY_STATUSES:
                    last = f"HTTP {status} for {_short(url)}"
                    if status in (429, 503):
                        ra = _retry_after(resp)
                        if ra is not None:
                            wait_s = min(ra, cfg.max_retry_after)
                else:
                    raise TileFetchError(f"HTTP {status} {resp.reason} for {_short(url)}")
            if attempt < cfg.retries:
                delay = wait_s if wait_s is not None else self._sleep_for(attempt)
                log.debug("retrying %s in %.2fs (%s)", _short(url), delay, last)
                time.sleep(delay)
        raise TileFetchError(f"gave up on tile {z}/{x}/{y} after {cfg.retries + 1} tries: {last}")


def _short(url: str) -> str:

    return _redact(url)
