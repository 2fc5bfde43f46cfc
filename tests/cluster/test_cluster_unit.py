"""tilegen.cluster pieces that need no running cluster."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest

from tilegen.cluster import _can_see, semaphore_name, validate_scheduler
from wildnav.errors import InvalidInputError


def test_validate_scheduler() -> None:
    assert validate_scheduler("local") == "local"
    assert validate_scheduler("tcp://10.0.0.5:8786") == "tcp://10.0.0.5:8786"
    assert validate_scheduler(" tls://head:8786 ") == "tls://head:8786"
    assert validate_scheduler("head:8786") == "tcp://head:8786"
    for bad in ("", "lokal", ":8786"):
        with pytest.raises(InvalidInputError, match="--scheduler"):
            validate_scheduler(bad)


def test_semaphore_name_is_per_host_and_limit() -> None:
    assert semaphore_name("tiles.example.org", 2) == "tilegen-http-tiles.example.org-2"
    assert semaphore_name("a", 1) != semaphore_name("a", 2)


def test_can_see(tmp_path) -> None:
    probe = tmp_path / "probe"
    probe.write_text("token", encoding="utf-8")
    assert _can_see(str(probe), "token")
    assert not _can_see(str(probe), "other")
    assert not _can_see(str(tmp_path / "absent"), "token")


def test_dask_is_not_a_core_import() -> None:
    """Importing tilegen, its build and its CLI (and even tilegen.cluster) never imports dask."""
    code = (
        "import sys, importlib\n"
        "for m in ('tilegen', 'tilegen.cluster', 'tilegen.build', 'tilegen.cli'):\n"
        "    try:\n"
        "        importlib.import_module(m)\n"
        "    except ModuleNotFoundError as e:\n"
        "        if e.name != m: raise\n"
        "bad = sorted(m for m in sys.modules if m == 'dask' or m.startswith(('dask.', 'distributed')))\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_run_on_executor_bounds_tasks_in_flight() -> None:
    from concurrent.futures import ThreadPoolExecutor

    from tilegen.cluster import run_on_executor

    lock = threading.Lock()
    state = {"now": 0, "peak": 0}

    def slow_square(x: int) -> int:
        with lock:
            state["now"] += 1
            state["peak"] = max(state["peak"], state["now"])
        time.sleep(0.01)
        with lock:
            state["now"] -= 1
        return x * x

    submitted: list[int] = []

    def tasks():
        for i in range(30):
            submitted.append(i)
            yield i

    with ThreadPoolExecutor(8) as pool:
        out = []
        for result in run_on_executor(tasks(), pool, slow_square, max_in_flight=3):
            out.append(result)
            assert len(submitted) - len(out) <= 3
    assert sorted(out) == [i * i for i in range(30)]
    assert state["peak"] <= 3


def test_run_on_executor_raises_the_first_error() -> None:
    from concurrent.futures import ThreadPoolExecutor

    from tilegen.cluster import run_on_executor

    def fail_on_5(x: int) -> int:
        if x == 5:
            raise InvalidInputError("task 5 is bad")
        return x

    with ThreadPoolExecutor(2) as pool, pytest.raises(InvalidInputError, match="task 5"):
        list(run_on_executor(range(20), pool, fail_on_5, max_in_flight=4))


def test_portable_tasks_makes_paths_absolute(tmp_path, monkeypatch, texture_raster) -> None:
    import shutil

    from tilegen.build import plan_build
    from tilegen.cluster import portable_tasks

    monkeypatch.chdir(tmp_path)
    shutil.copy(texture_raster, tmp_path / "area.tif")
    plan = plan_build(["area.tif"], "maps/rel", tile_size=(256, 200), cache_dir="cache")
    tasks = portable_tasks(plan.tasks)
    assert len(tasks) == len(plan.tasks)
    for task in tasks:
        assert task.map_dir == str(tmp_path / "maps" / "rel")
        assert task.fetch.cache_dir == str(tmp_path / "cache")
        assert all(f.path == str(tmp_path / "area.tif") for s in task.sources for f in s.files)
    # the default source-tile cache stays each worker's own home folder
    default = portable_tasks(plan_build(["area.tif"], "maps/rel2", tile_size=(256, 200)).tasks)
    assert {t.fetch.cache_dir for t in default} == {"~/.cache/tilegen"}
    # everything else is unchanged
    assert [t.tile_id for t in tasks] == [t.tile_id for t in plan.tasks]
    assert tasks[0].transform == plan.tasks[0].transform


def test_without_dask_the_scheduler_option_is_one_clear_error(tmp_path, monkeypatch, small_raster) -> None:
    """As on an install without the [cluster] extra: --scheduler fails with one line and exit 1."""
    from typer.testing import CliRunner

    from tilegen.cli import app
    from tilegen.cluster import ClusterError, import_distributed

    monkeypatch.setitem(sys.modules, "distributed", None)  # `import distributed` now raises ImportError
    with pytest.raises(ClusterError, match=r"pip install 'wildnav\[cluster\]'"):
        import_distributed()
    out = tmp_path / "m"
    result = CliRunner().invoke(
        app,
        ["build", "--source", str(small_raster), "--out", str(out), "--tile-size", "256x200", "--scheduler", "local"],
    )
    assert result.exit_code == 1
    assert "error: --scheduler needs dask.distributed" in result.output


def test_shared_mode_task_refuses_a_map_folder_it_cannot_see(tmp_path, small_raster) -> None:
    """A worker without the shared mount must not write tiles into a local look-alike folder."""
    from tilegen.build import plan_build
    from tilegen.cluster import ClusterError, run_tile_task_shared

    plan = plan_build([str(small_raster)], tmp_path / "m", tile_size=(256, 200))
    with pytest.raises(ClusterError, match="cannot see the map folder"):
        run_tile_task_shared(plan.tasks[0])
    assert not (tmp_path / "m").exists()
