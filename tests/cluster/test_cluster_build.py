"""tilegen builds on a real dask LocalCluster (2 worker processes): identical bytes, worker death, HTTP caps."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

from typer.testing import CliRunner

from tilegen.build import build_map, plan_build
from tilegen.cli import app
from tilegen.cluster import ClusterError, ClusterExecutor, semaphore_name, uninstall_cluster_limiters
from tilegen.inspect import verify_map
from wildnav.atomic import is_partial
from wildnav.geo import LngLatBbox
from wildnav.mapformat import MapFolder, sha256_file

TILE = (256, 200)


@pytest.fixture(scope="module")
def executor(scheduler_address: str) -> Iterator[ClusterExecutor]:
    with ClusterExecutor(scheduler_address) as ex:
        ex.wait_for_workers(2)
        yield ex


@pytest.fixture(scope="module")
def serial_map(texture_raster: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("serial") / "map"
    report = build_map([str(texture_raster)], out, tile_size=TILE, workers=1)
    assert report.complete and report.tiles_written > 40
    return out


def file_hashes(map_dir: Path) -> dict[str, str]:
    """sha256 of every file under tiles/ (hidden temp files included, so a leftover shows up)."""
    return {p.name: sha256_file(p) for p in sorted((map_dir / "tiles").iterdir())}


def records(map_dir: Path) -> list[dict[str, object]]:
    return [t.to_json() for t in MapFolder(map_dir).load().tiles]


def assert_verified(map_dir: Path, expected: Path) -> None:
    """Complete manifest, every tile's checksum right, no temp file left, same bytes and records as ``expected``."""
    _, problems = verify_map(map_dir)  # what `tilegen verify` checks (tiles, georeferencing, caches, leftovers)
    assert problems == []
    manifest = MapFolder(map_dir).load()
    assert manifest.complete and manifest.missing == []
    for rec in manifest.tiles:
        assert sha256_file(map_dir / rec.file) == rec.sha256, rec.id
    leftovers = [p.name for p in map_dir.rglob("*") if is_partial(p) or p.name.startswith(".tilegen-probe")]
    assert leftovers == []
    assert file_hashes(map_dir) == file_hashes(expected)
    assert records(map_dir) == records(expected)


def test_cluster_build_is_byte_identical_to_serial(
    executor: ClusterExecutor, texture_raster: Path, serial_map: Path, tmp_path: Path
) -> None:
    out = tmp_path / "cluster"
    report = build_map([str(texture_raster)], out, tile_size=TILE, executor=executor)
    assert report.complete and report.tiles_written == len(records(serial_map))
    assert_verified(out, serial_map)
    # a re-run resumes: nothing left to do, nothing submitted
    again = build_map([str(texture_raster)], out, tile_size=TILE, executor=executor)
    assert again.complete and again.tiles_written == 0 and again.tiles_skipped == report.tiles_written


def test_client_write_mode_is_byte_identical(
    executor: ClusterExecutor, texture_raster: Path, serial_map: Path, tmp_path: Path
) -> None:
    """--cluster-write client: workers ship the bytes, the client writes them (no shared map folder needed)."""
    out = tmp_path / "client"
    report = build_map([str(texture_raster)], out, tile_size=TILE, executor=executor, cluster_write="client")
    assert report.complete
    assert_verified(out, serial_map)


def npz_content(path: Path) -> dict[str, object]:
    """A feature cache's arrays and metadata, without its creation time."""
    with np.load(path) as npz:
        out: dict[str, object] = {k: npz[k].tobytes() for k in npz.files if k != "metadata"}
        meta = json.loads(str(npz["metadata"]))
    meta.pop("created", None)
    out["metadata"] = meta
    return out


@pytest.mark.parametrize("write", ["workers", "client"])
def test_cluster_feature_caches_match_serial(
    executor: ClusterExecutor, small_raster: Path, tmp_path: Path, write: str
) -> None:
    serial = build_map([str(small_raster)], tmp_path / "serial", tile_size=TILE, features="sift", workers=1)
    cluster = build_map(
        [str(small_raster)], tmp_path / "cluster", tile_size=TILE, features="sift", executor=executor,
        cluster_write=write,
    )  # fmt: skip
    assert serial.complete and cluster.complete
    assert_verified(tmp_path / "cluster", tmp_path / "serial")
    caches = sorted((tmp_path / "serial" / "features").rglob("*.npz"))
    assert len(caches) == serial.tiles_written
    for path in caches:
        twin = tmp_path / "cluster" / path.relative_to(tmp_path / "serial")
        assert npz_content(twin) == npz_content(path), path.name


def test_killed_worker_mid_build_loses_nothing(
    executor: ClusterExecutor, texture_raster: Path, serial_map: Path, tmp_path: Path
) -> None:
    out = tmp_path / "killed"
    pids = executor.worker_pids()
    assert len(pids) == 2
    killed: list[tuple[str, tuple[object, ...]]] = []

    def killer() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not killed:
            tiles = out / "tiles"
            if tiles.is_dir() and sum(1 for p in tiles.glob("r*.tif")) >= 4:
                processing = executor.client.processing()
                busy = [addr for addr, keys in processing.items() if keys and addr in pids]
                if busy:
                    os.kill(pids[busy[0]], signal.SIGKILL)
                    killed.append((busy[0], tuple(processing[busy[0]])))
                    return
            time.sleep(0.005)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    report = build_map([str(texture_raster)], out, tile_size=TILE, executor=executor)
    thread.join(timeout=5)
    assert killed, "the worker was not killed while it had tasks"
    assert killed[0][1], "the killed worker was processing no task"
    assert report.complete, report.missing
    assert_verified(out, serial_map)
    # the nanny brings the worker back; the cluster is whole again for the next test
    executor.wait_for_workers(2, timeout=60)
    assert killed[0][0] not in executor.worker_pids() or pids[killed[0][0]] not in executor.worker_pids().values()


def test_http_concurrency_is_capped_across_the_cluster(executor: ClusterExecutor, tile_server, tmp_path: Path) -> None:
    """2 workers x 2 fetch threads each would make 4 concurrent requests; the cluster-wide cap of 2 holds."""
    bbox = LngLatBbox(24.9400, 60.1700, 24.9480, 60.1730)
    kwargs = {"bbox": bbox, "zoom": 17, "tile_size": TILE, "max_connections": 2, "cache_dir": tmp_path / "cache"}
    plan = plan_build([tile_server.url], tmp_path / "http", **kwargs)
    assert len(plan.tasks) >= 4 and plan.source_tiles >= 8
    tile_server.reset()
    report = build_map([tile_server.url], tmp_path / "http", executor=executor, **kwargs)
    assert report.complete, report.messages
    assert tile_server.requests >= plan.source_tiles
    assert 1 <= tile_server.peak <= 2, f"server saw {tile_server.peak} concurrent requests"
    assert tile_server.user_agents and all(ua.startswith("tilegen/") for ua in tile_server.user_agents)
    # every request went through the scheduler's semaphore for this host
    host = tile_server.url.split("/")[2]
    name = semaphore_name(host, 2)

    def semaphore_state(dask_scheduler, name=name):  # runs on the scheduler
        ext = dask_scheduler.extensions["semaphores"]
        return ext.max_leases.get(name), ext.metrics["acquire_total"].get(name, 0)

    max_leases, acquired = executor.client.run_on_scheduler(semaphore_state)
    assert max_leases == 2
    assert acquired >= tile_server.requests

    # control: the same build through a plain dask executor, each worker with only its own per-process cap,
    # goes above 2 -- so the server would have seen it had the cluster-wide cap not held
    executor.client.run(uninstall_cluster_limiters)
    tile_server.reset()
    tile_server.delay_s = 0.1
    try:
        plain = executor.client.get_executor(pure=False)
        kwargs["cache_dir"] = tmp_path / "cache2"
        control = build_map([tile_server.url], tmp_path / "http2", executor=plain, workers=2, **kwargs)
    finally:
        tile_server.delay_s = 0.05
    assert control.complete
    assert tile_server.peak > 2, f"control run saw only {tile_server.peak} concurrent requests"


def test_cli_scheduler_build(scheduler_address: str, texture_raster: Path, serial_map: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli"
    result = CliRunner().invoke(
        app,
        ["build", "--source", str(texture_raster), "--out", str(out), "--tile-size", "256x200",
         "--scheduler", scheduler_address],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert_verified(out, serial_map)


def test_cli_bad_scheduler_is_one_clear_error(texture_raster: Path, tmp_path: Path) -> None:
    result = CliRunner().invoke(
        app, ["build", "--source", str(texture_raster), "--out", str(tmp_path / "m"), "--scheduler", "nonsense"]
    )
    assert result.exit_code == 1
    assert "--scheduler must be 'local' or an address" in result.output


def test_unreachable_scheduler(tmp_path: Path) -> None:
    with pytest.raises(ClusterError, match="cannot reach the dask scheduler"):
        ClusterExecutor("tcp://127.0.0.1:9", connect_timeout=2)


def test_scheduler_local_starts_and_stops_its_own_cluster(small_raster: Path, tmp_path: Path) -> None:
    psutil = pytest.importorskip("psutil")

    def children() -> set[int]:  # multiprocessing's resource tracker lives as long as this process: not a leftover
        return {
            p.pid for p in psutil.Process().children(recursive=True) if "resource_tracker" not in " ".join(p.cmdline())
        }

    before = children()
    serial = build_map([str(small_raster)], tmp_path / "serial", tile_size=TILE, workers=1)
    report = build_map([str(small_raster)], tmp_path / "local", tile_size=TILE, scheduler="local", workers=1)
    assert serial.complete and report.complete
    assert_verified(tmp_path / "local", tmp_path / "serial")
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        left = children() - before
        if not left:
            break
        time.sleep(0.2)
    assert not left, f"LocalCluster processes left running: {left}"


def test_cancelled_on_the_cluster_wakes_the_waiter(executor: ClusterExecutor) -> None:
    """A task cancelled on the dask side (scheduler restart, another client) ends the cf future too."""
    import concurrent.futures as cf

    future = executor.submit(time.sleep, 3)
    time.sleep(0.5)
    with executor._pending_lock:
        dask_futures = list(executor._pending)
    executor.client.cancel(dask_futures)
    done, _ = cf.wait([future], timeout=20)
    assert future in done and future.cancelled()


def test_task_errors_come_back_with_their_type(executor: ClusterExecutor) -> None:
    """A tilegen error comes back at once (not retried); any other error after the retries."""
    import operator

    from tilegen.sources import parse_source
    from wildnav.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="is not a file, folder, glob"):
        executor.submit(parse_source, "/no/such/raster.tif").result(timeout=60)
    with pytest.raises(ZeroDivisionError):
        executor.submit(operator.truediv, 1, 0).result(timeout=60)
    assert executor.submit(operator.add, 2, 3).result(timeout=60) == 5
