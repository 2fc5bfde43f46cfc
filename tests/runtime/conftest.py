"""Session fixtures for the ONNX runtime tests: the exported models (kept in pytest's cache folder between runs,
exported again only when the source weights change), a small ALIKED map of the shared small world built by
``tilegen build --features aliked``, and a short simulated flight over it."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.worldkit import MAP_TILE_SIZE

pytest.importorskip("onnxruntime")


@pytest.fixture(scope="session", autouse=True)
def _two_threads():
    from wildnav.features import configure_threads

    configure_threads(2)


@pytest.fixture(scope="session")
def aliked_world_map(small_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``tilegen build --features aliked`` of the shared small world (320x240 tiles, one worker)."""
    from typer.testing import CliRunner

    from tilegen.cli import app as tilegen_app

    out = tmp_path_factory.mktemp("aliked_world_map") / "map"
    res = CliRunner().invoke(tilegen_app, ["-q", "build", "--source", str(small_world), "--out", str(out),
                                           "--tile-size", MAP_TILE_SIZE, "--features", "aliked", "--workers", "1"])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="session")
def aliked_flight(small_world: Path, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Four simulated photos (JPEG with DJI XMP and capture times) over the small world."""
    from wildnav.simulate import simulate_flight

    shots = simulate_flight(small_world, tmp_path_factory.mktemp("runtime_shots"), count=4, altitude_m=80.0,
                            width=480, seed=2)
    return [Path(s.path) for s in shots]


@pytest.fixture(scope="session")
def flight_bundle(aliked_world_map: Path, onnx_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``tilegen pack`` of the small ALIKED map, with its ONNX models (the default ``--models auto``)."""
    from typer.testing import CliRunner

    from tilegen.cli import app as tilegen_app

    out = tmp_path_factory.mktemp("flight_bundle") / "field.wnav"
    res = CliRunner().invoke(tilegen_app, ["pack", str(aliked_world_map), "--out", str(out), "--onnx-dir",
                                           str(onnx_dir), "--no-load-check"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "ONNX models" in res.output and "without torch" in res.output
    return out


@pytest.fixture(scope="session")
def disk_world_map(small_world: Path, disk_onnx_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``tilegen build --features disk`` of the shared small world (320x240 tiles, one worker: the ``disk`` level
    only)."""
    from typer.testing import CliRunner

    from tilegen.cli import app as tilegen_app

    out = tmp_path_factory.mktemp("disk_world_map") / "map"
    res = CliRunner().invoke(tilegen_app, ["-q", "build", "--source", str(small_world), "--out", str(out),
                                           "--tile-size", MAP_TILE_SIZE, "--features", "disk", "--workers", "1"])
    assert res.exit_code == 0, res.output
    return out
