"""Run tilegen's per-tile tasks on a ``dask.distributed`` cluster (optional extra: ``pip install wildnav[cluster]``).

:class:`ClusterExecutor` is a :class:`concurrent.futures.Executor`: ``build_map(..., executor=...)`` consumes it
exactly like its own process pool (``submit`` + ``concurrent.futures.as_completed``). Each task runs the same
pure :func:`tilegen.build.run_tile_task` on a worker, which reads its window (a raster path every worker can
reach, or the tile server), writes its tile and feature cache atomically into the map folder (which must be on
a filesystem shared by the client and every worker) and returns its record with the tile's sha256. The client
alone writes the manifest.

Failure model:

* A worker that dies mid-task (killed, out of memory, machine lost) loses nothing: the scheduler reruns its
  tasks elsewhere (up to ``distributed.scheduler.allowed-failures`` worker deaths per task), and atomic writes
  (temp file + rename) mean a half-written tile never takes a tile's name. A task that *raises* is retried
  ``retries`` times.
* HTTP politeness limits hold for the whole cluster, not per worker: every worker's HTTP client takes a lease
  from one ``distributed.Semaphore`` per host (named ``tilegen-http-<host>-<limit>``) around each request.

``dask`` is imported only when a :class:`ClusterExecutor` is made, never by ``import tilegen``.
"""

from __future__ import annotations

import concurrent.futures as cf
import functools
import logging
import os
import threading
import uuid
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from wildnav.errors import InvalidInputError, WildnavError

logger = logging.getLogger(__name__)

LOCAL = "local"
DEFAULT_RETRIES = 2
SEMAPHORE_PREFIX = "tilegen-http-"


class ClusterError(WildnavError):
    """The dask cluster cannot be used (dask missing, scheduler unreachable, map folder not shared)."""


def import_distributed() -> Any:
    """``distributed``, or a clear error telling how to install the optional extra."""
    try:
        import distributed
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ClusterError(
            "--scheduler needs dask.distributed, which is not installed: pip install 'wildnav[cluster]'"
        ) from exc
    return distributed


def semaphore_name(host: str, limit: int) -> str:
    """The cluster-wide semaphore that caps connections to ``host`` at ``limit``."""
    return f"{SEMAPHORE_PREFIX}{host}-{int(limit)}"


def validate_scheduler(scheduler: str) -> str:
    """``"local"`` or a scheduler address such as ``tcp://HOST:8786``; raise InvalidInputError otherwise."""
    scheduler = scheduler.strip()
    if scheduler == LOCAL or "://" in scheduler:
        return scheduler
    if scheduler and ":" in scheduler and not scheduler.startswith(":"):
        return f"tcp://{scheduler}"  # HOST:PORT, as dask itself accepts
    raise InvalidInputError(f"--scheduler must be 'local' or an address like tcp://HOST:8786, got {scheduler!r}")


# ---------------------------------------------------------------------------------------------------------------
# Worker side: cluster-wide HTTP limiter, installed once per worker process


class _LeaseLimiter:
    """A limiter (acquire/release and context manager) backed by a ``distributed.Semaphore``."""

    def __init__(self, name: str, limit: int) -> None:
        from distributed import Semaphore

        self.name = name
        self.limit = limit
        self._semaphore = Semaphore(max_leases=limit, name=name)

    def acquire(self, blocking: bool = True, timeout: float | None = None) -> bool:
        return bool(self._semaphore.acquire(timeout=timeout if blocking else 0))

    def release(self) -> None:
        self._semaphore.release()

    def __enter__(self) -> _LeaseLimiter:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


_limiters: dict[str, _LeaseLimiter] = {}
_limiters_lock = threading.Lock()


def cluster_limiter(host: str, limit: int) -> _LeaseLimiter:
    """The (per-process cached) cluster-wide limiter for ``host`` with ``limit`` concurrent connections."""
    name = semaphore_name(host, limit)
    with _limiters_lock:
        limiter = _limiters.get(name)
        if limiter is None:
            limiter = _limiters[name] = _LeaseLimiter(name, limit)
        return limiter


def _install_cluster_limits() -> None:
    """Make this worker process's tilegen HTTP client take its per-host limits from the cluster."""
    from tilegen import http

    http.set_limiter_factory(cluster_limiter)


def _run_on_worker(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """What a worker runs: install the cluster-wide HTTP limits (once), then ``fn(*args, **kwargs)``."""
    _install_cluster_limits()
    return fn(*args, **kwargs)


def _worker_info() -> dict[str, Any]:
    import tilegen

    return {"pid": os.getpid(), "version": tilegen.__version__}


def _can_see(path: str, token: str) -> bool:
    try:
        return Path(path).read_text(encoding="utf-8") == token
    except OSError:
        return False


# ---------------------------------------------------------------------------------------------------------------
# Client side


class ClusterExecutor(cf.Executor):
    """A ``concurrent.futures`` executor running tasks on a dask cluster.

    ``scheduler`` is ``"local"`` (start a ``LocalCluster`` of ``n_workers`` processes on this machine) or the
    address of a running scheduler (``tcp://HOST:8786``). Returned futures are plain
    :class:`concurrent.futures.Future` objects, so ``concurrent.futures.as_completed``/``wait`` work on them.
    Use as a context manager; :meth:`shutdown` closes the client and any cluster it started.
    """

    def __init__(
        self,
        scheduler: str = LOCAL,
        *,
        n_workers: int | None = None,
        threads_per_worker: int = 1,
        memory_limit: str | int | None = "auto",
        retries: int = DEFAULT_RETRIES,
        connect_timeout: float = 30.0,
    ) -> None:
        distributed = import_distributed()
        self.scheduler = validate_scheduler(scheduler)
        self.retries = int(retries)
        self._cluster: Any = None
        try:
            if self.scheduler == LOCAL:
                self._cluster = distributed.LocalCluster(
                    n_workers=n_workers or os.cpu_count() or 1,
                    threads_per_worker=threads_per_worker,
                    processes=True,
                    memory_limit=memory_limit,
                    dashboard_address=None,
                )
                self.client = distributed.Client(self._cluster, set_as_default=False)
            else:
                self.client = distributed.Client(self.scheduler, timeout=connect_timeout, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            self._close_cluster()
            raise ClusterError(f"cannot reach the dask scheduler at {self.scheduler}: {exc}") from exc
        self._executor = self.client.get_executor(pure=False, retries=self.retries)
        logger.info("dask cluster %s: %d workers", self.address, len(self.workers()))

    # -- information -------------------------------------------------------------------------------------------
    @property
    def address(self) -> str:
        return str(self.client.scheduler.address)

    def workers(self) -> dict[str, dict[str, Any]]:
        """Worker address -> {pid, version} for every worker now connected."""
        if not self.client.scheduler_info().get("workers"):
            return {}
        return self.client.run(_worker_info)

    def worker_pids(self) -> dict[str, int]:
        """Worker address -> process id."""
        return {addr: int(info["pid"]) for addr, info in self.workers().items()}

    # -- checks ------------------------------------------------------------------------------------------------
    def wait_for_workers(self, n: int = 1, timeout: float = 60.0) -> None:
        """Block until ``n`` workers are connected, or raise ClusterError."""
        try:
            self.client.wait_for_workers(n, timeout=timeout)
        except TimeoutError as exc:
            raise ClusterError(f"no {n} dask worker(s) connected to {self.address} within {timeout:.0f} s") from exc

    def check_workers(self, map_dir: str | Path) -> None:
        """Every worker runs the same tilegen version and sees ``map_dir`` (a shared filesystem)."""
        import tilegen

        self.wait_for_workers(1)
        try:
            infos = self.workers()
        except ImportError as exc:
            raise ClusterError(f"the dask workers cannot import tilegen ({exc}): install wildnav on them") from exc
        wrong = {a: i["version"] for a, i in infos.items() if i["version"] != tilegen.__version__}
        if wrong:
            raise ClusterError(
                f"dask workers run another tilegen version than this client ({tilegen.__version__}): {wrong}"
            )
        root = Path(map_dir).resolve()
        root.mkdir(parents=True, exist_ok=True)
        token = uuid.uuid4().hex
        probe = root / f".tilegen-probe-{token}"
        probe.write_text(token, encoding="utf-8")
        try:
            seen = self.client.run(_can_see, str(probe), token)
        finally:
            probe.unlink(missing_ok=True)
        blind = sorted(addr for addr, ok in seen.items() if not ok)
        if blind:
            raise ClusterError(
                f"map folder {root} is not visible to dask worker(s) {', '.join(blind)}: "
                "--scheduler builds write into the map folder from the workers, so it must be on a shared filesystem "
                "mounted at the same path everywhere"
            )

    # -- concurrent.futures.Executor ---------------------------------------------------------------------------
    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future[Any]:
        """Run ``fn(*args, **kwargs)`` on a worker (not pure: reruns are allowed, results are not shared)."""
        return self._executor.submit(functools.partial(_run_on_worker, fn), *args, **kwargs)

    def map(
        self, fn: Callable[..., Any], *iterables: Iterable[Any], timeout: float | None = None, chunksize: int = 1
    ) -> Iterator[Any]:
        futures = [self.submit(fn, *args) for args in zip(*iterables, strict=False)]

        def results() -> Iterator[Any]:
            try:
                for future in futures:
                    yield future.result(timeout=timeout)
            finally:
                for future in futures:
                    future.cancel()

        return results()

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        try:
            self._executor.shutdown(wait=wait and not cancel_futures)
        finally:
            self.client.close()
            self._close_cluster()

    def _close_cluster(self) -> None:
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None


def run_tasks(
    tasks: Iterable[Any],
    scheduler: str = LOCAL,
    *,
    fn: Callable[[Any], Any] | None = None,
    **executor_kwargs: Any,
) -> Iterator[Any]:
    """Run ``fn(task)`` (default :func:`tilegen.build.run_tile_task`) for every task on a cluster; yield results
    as they complete. Raises the first task error after its retries are spent."""
    if fn is None:
        from tilegen.build import run_tile_task as fn
    with ClusterExecutor(scheduler, **executor_kwargs) as executor:
        futures = [executor.submit(fn, task) for task in tasks]
        for future in cf.as_completed(futures):
            yield future.result()


__all__ = [
    "ClusterError",
    "ClusterExecutor",
    "cluster_limiter",
    "import_distributed",
    "run_tasks",
    "semaphore_name",
    "validate_scheduler",
]
