"""Run tilegen's per-tile tasks on a ``dask.distributed`` cluster (optional extra: ``pip install wildnav[cluster]``).

:class:`ClusterExecutor` is a :class:`concurrent.futures.Executor`, and :func:`run_on_executor` drains a task list
through any such executor with a bounded number of tasks in flight; ``build_map(..., scheduler=...)`` or
``build_map(..., executor=...)`` uses them. Each task runs the same pure :func:`tilegen.build.run_tile_task` on a
worker, which reads its window (a raster path every worker can reach, or the tile server), writes its tile and
feature cache atomically into the map folder and returns its record with the tile's sha256. The map folder
must then be on a filesystem shared by the client and every worker, mounted at the same path (checked before
the build starts). With ``write="client"`` a worker renders into a scratch folder and returns the files' bytes,
which the client checks and writes: no shared map folder needed. The client alone writes ``map.json``.

Failure model:

* A worker that dies mid-task (killed, out of memory, machine lost) loses nothing: the scheduler reruns its
  tasks elsewhere (up to ``distributed.scheduler.allowed-failures`` worker deaths per task), and atomic writes
  (temp file + rename) mean a half-written tile never takes a tile's name. Results are fetched and released
  as soon as a task ends, so tiles already delivered are not recomputed when a worker is lost later.
* A task raising a :class:`~wildnav.errors.WildnavError` (a server refusing access, an unreadable raster) fails
  the build at once, as in the serial path; any other exception (a flaky network filesystem, ...) is retried
  ``retries`` times first.
* HTTP politeness limits hold for the whole cluster, not per worker: each worker makes its host limiters
  (:func:`tilegen.http.set_limiter_factory`) from ``distributed.Semaphore`` objects named
  ``tilegen-http-<host>-<limit>`` held by the scheduler, so at most ``limit`` requests to a host run at once
  across all workers (and across concurrent builds using the same limit).

``dask`` is imported only when a cluster is used, never by ``import tilegen`` or ``import tilegen.cluster``.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import functools
import logging
import os
import sys
import threading
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import tilegen
from tilegen import http
from tilegen.http import DEFAULT_CACHE_DIR
from tilegen.tiletask import TileResult, TileTask, run_tile_task
from wildnav.atomic import is_partial, write_bytes_atomic
from wildnav.errors import InvalidInputError, WildnavError
from wildnav.mapformat import MANIFEST_NAME

logger = logging.getLogger(__name__)

LOCAL = "local"
DEFAULT_RETRIES = 2
SEMAPHORE_PREFIX = "tilegen-http-"
IN_FLIGHT_PER_THREAD = 4  # tasks queued per worker thread: keeps workers busy, bounds client/scheduler memory


class ClusterError(WildnavError):
    """The dask cluster cannot be used (dask missing, scheduler unreachable, map folder not shared, ...)."""


def import_distributed() -> Any:
    """``distributed``, or a clear error telling how to install the optional extra.

    dask sets its own loggers to INFO when imported; they are brought back to the application's level (the
    CLI's ``-v``/``-q``) so that a build does not print dozens of cluster lines by default.
    """
    first = "distributed" not in sys.modules
    try:
        import distributed
    except ImportError as exc:
        raise ClusterError(
            "--scheduler needs dask.distributed, which is not installed: pip install 'wildnav[cluster]'"
        ) from exc
    if first:
        app_level = logging.getLogger().getEffectiveLevel()
        for name in ("distributed", "distributed.client", "distributed.scheduler", "distributed.nanny"):
            log = logging.getLogger(name)
            if log.level and log.level < app_level:
                log.setLevel(app_level)
    return distributed


def semaphore_name(host: str, limit: int) -> str:
    """The cluster-wide semaphore that caps concurrent connections to ``host`` at ``limit``."""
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
# Worker side


class ClusterLimiter:
    """A host limiter (acquire/release, context manager) backed by a scheduler-held ``distributed.Semaphore``."""

    def __init__(self, host: str, limit: int, *, scheduler_rpc: Any = None, loop: Any = None) -> None:
        from distributed import Semaphore

        self.host = host
        self.limit = int(limit)
        self.name = semaphore_name(host, limit)
        # bound explicitly: the HTTP client may make its limiter in a fetch thread, outside any task context
        self._semaphore = Semaphore(max_leases=self.limit, name=self.name, scheduler_rpc=scheduler_rpc, loop=loop)

    def acquire(self, blocking: bool = True, timeout: float | None = None) -> bool:
        return bool(self._semaphore.acquire(timeout=timeout if blocking else 0))

    def release(self) -> None:
        self._semaphore.release()

    def __enter__(self) -> ClusterLimiter:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


_installed = False
_installed_lock = threading.Lock()


def install_cluster_limiters() -> None:
    """Make this worker process's tilegen HTTP client take every host limit from the cluster's semaphores (once).

    Call it from a task: the semaphores are bound to the worker running it.
    """
    global _installed
    with _installed_lock:
        if not _installed:
            from distributed import get_worker


            worker = get_worker()
            http.set_limiter_factory(
                functools.partial(ClusterLimiter, scheduler_rpc=worker.scheduler, loop=worker.loop)
            )
            _installed = True


def uninstall_cluster_limiters() -> None:
    """Go back to this process's own per-host limiters (threading semaphores); the next cluster task reinstalls."""
    global _installed
    with _installed_lock:

        http.set_limiter_factory(None)
        _installed = False


@dataclasses.dataclass
class _Raised:
    """A WildnavError raised by a task, returned (not raised) so that dask does not retry it."""

    error: BaseException


def _run_on_worker(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """What a worker runs: install the cluster-wide HTTP limiters (once), then ``fn(*args, **kwargs)``."""
    install_cluster_limiters()
    try:
        return fn(*args, **kwargs)
    except WildnavError as exc:
        return _Raised(exc)


def _worker_info() -> dict[str, Any]:

    return {"pid": os.getpid(), "version": tilegen.__version__}


def _can_see(path: str, token: str) -> bool:
    try:
        return Path(path).read_text(encoding="utf-8") == token
    except OSError:
        return False


def _missing_paths(paths: Sequence[str]) -> list[str]:
    return [p for p in paths if not Path(p).exists()]


# ---------------------------------------------------------------------------------------------------------------
# Client side


class ClusterExecutor(cf.Executor):
    """A ``concurrent.futures`` executor running tasks on a dask cluster.

    ``scheduler`` is ``"local"`` (start a ``LocalCluster`` of ``n_workers`` processes on this machine, default:
    the CPU count) or the address of a running scheduler (``tcp://HOST:8786``). Returned futures are plain
    :class:`concurrent.futures.Future` objects, so ``concurrent.futures.as_completed``/``wait`` work on them.
    Use as a context manager; :meth:`shutdown` closes the client and any cluster it started.
    """

    is_cluster = True  # build_map routes executors with this flag through cluster_results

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
        self._pending: set[Any] = set()  # dask futures not yet delivered
        self._pending_lock = threading.Lock()
        self._shutdown = False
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
        logger.info("dask scheduler %s (%s)", self.address, "local cluster" if self._cluster else "remote")

    # -- information -------------------------------------------------------------------------------------------
    @property
    def address(self) -> str:
        return str(self.client.scheduler.address)

    def nthreads(self) -> int:
        """Worker threads now connected (from the client's cached view of the scheduler)."""
        workers = self.client.scheduler_info().get("workers", {})
        return sum(int(w.get("nthreads", 1)) for w in workers.values())

    def max_in_flight(self) -> int:
        """How many tasks to keep submitted at once."""
        return max(8, IN_FLIGHT_PER_THREAD * self.nthreads())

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

    def check_workers(self, map_dir: str | Path | None, inputs: Sequence[str] = ()) -> None:
        """Every worker runs this tilegen version, sees ``map_dir`` (a shared filesystem; None: not needed) and the
        ``inputs`` (source rasters)."""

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
        if map_dir is not None:
            self._check_shared(Path(map_dir).resolve())
        if inputs:
            lost = {a: m for a, m in self.client.run(_missing_paths, list(inputs)).items() if m}
            if lost:
                addr, paths = next(iter(lost.items()))
                raise ClusterError(
                    f"dask worker {addr} cannot see source raster {paths[0]}"
                    + (f" (and {len(paths) - 1} more)" if len(paths) > 1 else "")
                    + ": put the rasters on the shared filesystem"
                )

    def _check_shared(self, root: Path) -> None:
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
                f"map folder {root} is not visible to dask worker(s) {', '.join(blind)}: workers write the tiles, "
                "so the map folder must be on a shared filesystem mounted at the same path (or use --cluster-write "
                "client)"
            )

    # -- concurrent.futures.Executor ---------------------------------------------------------------------------
    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future[Any]:
        """Run ``fn(*args, **kwargs)`` on a worker; return a :class:`concurrent.futures.Future` of its result.

        Tasks are not pure (each submission runs; reruns are allowed). Once its result is fetched the dask future
        is released, so a worker lost later does not make the cluster recompute tasks already delivered.
        """
        if self._shutdown:
            raise RuntimeError("cannot submit to a ClusterExecutor after shutdown")
        dask_future = self.client.submit(
            functools.partial(_run_on_worker, fn), *args, pure=False, retries=self.retries, **kwargs
        )
        future: cf.Future[Any] = cf.Future()
        with self._pending_lock:
            self._pending.add(dask_future)

        async def deliver() -> None:  # on the client's event loop: results are fetched concurrently
            try:
                outcome = await dask_future._result(raiseit=False)
                if dask_future.status == "cancelled":
                    future.cancel()
                    future.set_running_or_notify_cancel()  # wakes wait()/as_completed() on it
                elif not future.set_running_or_notify_cancel():
                    pass  # cancelled by the caller meanwhile; from here on it can no longer be
                elif dask_future.status == "finished":
                    if isinstance(outcome, _Raised):
                        future.set_exception(outcome.error)
                    else:
                        future.set_result(outcome)
                else:
                    future.set_exception(_explain(outcome[1]))  # (type, exception, traceback)
            except BaseException as exc:  # the result could not be fetched
                if not future.done() and (future.running() or future.set_running_or_notify_cancel()):
                    future.set_exception(exc)
            finally:
                with self._pending_lock:
                    self._pending.discard(dask_future)
                dask_future.release()

        def cancel_dask(f: cf.Future[Any]) -> None:
            if f.cancelled():
                dask_future.cancel()

        future.add_done_callback(cancel_dask)
        self.client.loop.add_callback(deliver)
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Stop accepting tasks; wait for (or cancel) those pending; close the client and any cluster started."""
        if self._shutdown:
            return
        self._shutdown = True
        try:
            with self._pending_lock:
                pending = list(self._pending)
            if pending:
                if wait and not cancel_futures:
                    import_distributed().wait(pending)
                else:
                    self.client.cancel(pending)
        finally:
            self.client.close()
            self._close_cluster()

    def _close_cluster(self) -> None:
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None


def _explain(exc: BaseException | None) -> BaseException:
    """Turn dask's KilledWorker into a ClusterError that says what it means."""
    if exc is not None and type(exc).__name__ == "KilledWorker":
        return ClusterError(
            f"a tile task killed {getattr(exc, 'allowed_failures', 3) + 1} dask workers in a row "
            f"(out of memory? raise the workers' --memory-limit): {exc}"
        )
    return exc if exc is not None else ClusterError("a dask task failed without an exception")


def run_on_executor(
    tasks: Iterable[Any],
    executor: cf.Executor,
    fn: Callable[[Any], Any] | None = None,
    *,
    max_in_flight: int | None = None,
) -> Iterator[Any]:
    """Yield ``fn(task)`` (default :func:`tilegen.build.run_tile_task`) for every task as each completes, keeping
    at most ``max_in_flight`` submitted (default: the executor's ``max_in_flight()``, else 8). The first task error
    is raised after the remaining submitted tasks are cancelled."""
    if fn is None:
        fn = run_tile_task
    it = iter(tasks)
    pending: set[cf.Future[Any]] = set()
    try:
        while True:
            limit = max_in_flight or (executor.max_in_flight() if hasattr(executor, "max_in_flight") else 8)
            while len(pending) < limit:
                task = next(it, None)
                if task is None:
                    break
                pending.add(executor.submit(fn, task))
            if not pending:
                return
            done, pending = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            for future in done:
                yield future.result()
    finally:
        for future in pending:
            future.cancel()


DEFAULT_CACHE_TEMPLATE = "~/.cache/tilegen"  # expanded by each worker (tilegen.http.TileCache)


def portable_tasks(tasks: Sequence[TileTask]) -> list[TileTask]:
    """The tasks with every path made absolute (map folder, source rasters, an explicit tile cache), as remote
    workers need; the default tile cache becomes each worker's own ``~/.cache/tilegen``."""
    resolved: dict[int, Any] = {}

    def spec_abs(spec: Any) -> Any:
        if id(spec) not in resolved:
            files = tuple(dataclasses.replace(f, path=str(Path(f.path).resolve())) for f in spec.files)
            resolved[id(spec)] = dataclasses.replace(spec, files=files) if spec.files else spec
        return resolved[id(spec)]


    out = []
    for task in tasks:
        fetch = task.fetch
        if fetch.cache_dir == str(DEFAULT_CACHE_DIR):  # the default: each worker's own ~/.cache/tilegen
            fetch = dataclasses.replace(fetch, cache_dir=DEFAULT_CACHE_TEMPLATE)
        elif fetch.cache_dir:
            fetch = dataclasses.replace(fetch, cache_dir=str(Path(fetch.cache_dir).expanduser().resolve()))
        out.append(
            dataclasses.replace(
                task,
                map_dir=str(Path(task.map_dir).resolve()),
                sources=tuple(spec_abs(s) for s in task.sources),
                fetch=fetch,
            )
        )
    return out


def run_tile_task_shared(task: TileTask) -> TileResult:
    """Run a tile task that writes into the shared map folder, after checking this worker really sees that folder
    (a worker that joined after the start-up check, on a machine without the mount, would otherwise write its
    tiles into a local folder of the same name)."""

    if not (Path(task.map_dir) / MANIFEST_NAME).is_file():
        import socket

        raise ClusterError(
            f"dask worker on {socket.gethostname()} cannot see the map folder {task.map_dir} (no {MANIFEST_NAME} "
            "there): mount the shared filesystem at the same path on every worker, or use --cluster-write client"
        )
    return run_tile_task(task)


@dataclasses.dataclass
class ShippedTile:
    """A tile task's result plus the bytes of the files it wrote (relative path -> bytes), for the client to write."""

    result: Any
    files: dict[str, bytes]


def run_tile_task_shipped(task: TileTask) -> ShippedTile:
    """Run a tile task into a scratch folder on the worker and return the files' bytes instead of leaving them."""
    import tempfile


    with tempfile.TemporaryDirectory(prefix="tilegen-task-") as tmp:
        result = run_tile_task(dataclasses.replace(task, map_dir=tmp))
        root = Path(tmp)
        files = {
            p.relative_to(root).as_posix(): p.read_bytes()
            for p in sorted(root.rglob("*"))
            if p.is_file() and not is_partial(p)
        }
    return ShippedTile(result, files)


def _write_shipped(shipped: ShippedTile, map_dir: Path) -> Any:
    """Write a shipped tile's files atomically under ``map_dir`` after checking the tile's checksum."""
    import hashlib


    result = shipped.result
    record = getattr(result, "record", None)
    if record is not None:
        data = shipped.files.get(record.file)
        if data is None or hashlib.sha256(data).hexdigest() != record.sha256:
            raise ClusterError(f"tile {record.id} came back from its worker damaged or incomplete")
    elif getattr(result, "status", "") == "empty":
        (map_dir / "tiles" / f"{result.tile_id}.tif").unlink(missing_ok=True)
    root = map_dir.resolve()
    for rel, data in shipped.files.items():
        target = (root / rel).resolve()
        if root not in target.parents:
            raise ClusterError(f"a worker returned a file outside the map folder: {rel!r}")
        write_bytes_atomic(target, data)
    return result


WRITE_MODES = ("workers", "client")


def sweep_partials(map_dir: Path) -> int:
    """Remove the temp files that killed tasks left in the map folder's tiles/ and features/; return how many."""

    removed = 0
    for sub in ("tiles", "features"):
        base = map_dir / sub
        if not base.is_dir():
            continue
        for p in base.rglob(".*"):
            if p.is_file() and is_partial(p):
                p.unlink(missing_ok=True)
                removed += 1
    if removed:
        logger.info("removed %d temp file(s) left by interrupted tile tasks in %s", removed, map_dir)
    return removed


def cluster_results(
    tasks: Sequence[TileTask],
    *,
    scheduler: str | None = None,
    executor: cf.Executor | None = None,
    n_workers: int | None = None,
    max_in_flight: int | None = None,
    write: str = "workers",
) -> Iterator[TileResult]:
    """Run tile tasks on ``executor`` (e.g. a :class:`ClusterExecutor`), or on a cluster started or joined for this
    call from ``scheduler`` (``"local"`` or ``tcp://HOST:8786``); yield each :class:`TileResult` as it completes.

    ``write="workers"``: workers write tiles and caches into the map folder (a shared filesystem).
    ``write="client"``: workers return the files' bytes and this process writes them (no shared map folder needed;
    every tile then crosses the network to the client).
    """
    if write not in WRITE_MODES:
        raise InvalidInputError(f"cluster write mode must be one of {', '.join(WRITE_MODES)}, got {write!r}")
    if executor is None and scheduler is None:
        raise InvalidInputError("cluster_results needs a scheduler or an executor")
    if not tasks:
        return
    own = executor is None
    if executor is None:
        executor = ClusterExecutor(scheduler or LOCAL, n_workers=n_workers)
    try:
        portable = portable_tasks(tasks)
        map_dir = Path(portable[0].map_dir)
        if isinstance(executor, ClusterExecutor):
            inputs = sorted({f.path for s in portable[0].sources for f in s.files})
            executor.check_workers(map_dir if write == "workers" else None, inputs)
            logger.info("building %d tiles on %d dask worker threads", len(portable), executor.nthreads())
        if write == "workers":
            yield from run_on_executor(portable, executor, run_tile_task_shared, max_in_flight=max_in_flight)
            sweep_partials(map_dir)  # temp files of tasks whose worker was killed mid-write
        else:
            for shipped in run_on_executor(portable, executor, run_tile_task_shipped, max_in_flight=max_in_flight):
                yield _write_shipped(shipped, map_dir)
    finally:
        if own:
            executor.shutdown(wait=False, cancel_futures=True)


__all__ = [
    "WRITE_MODES",
    "ClusterError",
    "ClusterExecutor",
    "ClusterLimiter",
    "ShippedTile",
    "cluster_results",
    "import_distributed",
    "install_cluster_limiters",
    "portable_tasks",
    "run_on_executor",
    "run_tile_task_shared",
    "run_tile_task_shipped",
    "semaphore_name",
    "sweep_partials",
    "uninstall_cluster_limiters",
    "validate_scheduler",
]
