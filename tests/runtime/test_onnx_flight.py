"""A flight on the ONNX runtime: the same fixes as on torch, and neither torch nor kornia imported."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.conftest import ROOT
from tests.runtime.runkit import Fixes, flight_fixes
from wildnav.geo import distance_m
from wildnav.localize import build_localizer


@pytest.fixture(scope="module")
def fixes_by_runtime(aliked_world_map: Path, aliked_flight: list[Path], onnx_dir: Path) -> Callable[[str], Fixes]:
    """The flight's outcomes per runtime, each localized once for this module."""
    cache: dict[str, Fixes] = {}

    def get(runtime: str) -> Fixes:
        if runtime not in cache:
            cache[runtime] = flight_fixes(aliked_world_map, "aliked", aliked_flight, runtime, onnx_dir)
        return cache[runtime]

    return get


def test_onnx_runtime_gives_the_torch_fixes(fixes_by_runtime: Callable[[str], Fixes]):
    torch_fixes = fixes_by_runtime("torch")
    onnx_fixes = fixes_by_runtime("onnx")
    assert sum(s == "fix" for s, *_ in torch_fixes.values()) >= 3
    assert {n: v[0] for n, v in onnx_fixes.items()} == {n: v[0] for n, v in torch_fixes.items()}
    for name, (status, lat, lon, sigma) in torch_fixes.items():
        if status != "fix":
            continue
        _, lat2, lon2, sigma2 = onnx_fixes[name]
        assert distance_m(lon, lat, lon2, lat2) < 0.1, name
        assert abs(sigma2 - sigma) <= 0.05 * sigma, name


def test_onnx_flight_imports_neither_torch_nor_kornia(aliked_world_map: Path, aliked_flight: list[Path],
                                                      onnx_dir: Path, tmp_path: Path):
    """``wildnav run --runtime onnx`` in a fresh process: fixes written, torch and kornia never imported."""
    out = tmp_path / "fixes.csv"
    args = ["run", "--map", str(aliked_world_map), "--photos", *map(str, aliked_flight[:2]), "--out", str(out),
            "--runtime", "onnx", "--onnx-dir", str(onnx_dir), "--threads", "2", "--no-progress"]
    code = (
        "import sys, json\n"
        "from wildnav.cli import app\n"
        "try:\n"
        f"    app({json.dumps(args)})\n"
        "except SystemExit as e:\n"
        "    assert not e.code, e.code\n"
        "print(json.dumps({m: m in sys.modules for m in ('torch', 'kornia', 'onnxruntime')}))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    loaded = json.loads(res.stdout.strip().splitlines()[-1])
    assert loaded == {"torch": False, "kornia": False, "onnxruntime": True}, res.stdout
    assert "runtime onnx" in res.stderr
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows].count("fix") >= 1


def test_run_with_runtime_onnx_and_no_models_is_one_error_line(aliked_world_map: Path, aliked_flight: list[Path],
                                                               tmp_path: Path):
    from typer.testing import CliRunner

    from wildnav.cli import app

    res = CliRunner().invoke(app, ["run", "--map", str(aliked_world_map), "--photos", str(aliked_flight[0]),
                                   "--out", str(tmp_path / "x.csv"), "--runtime", "onnx", "--onnx-dir",
                                   str(tmp_path / "none"), "--no-progress"])  # fmt: skip
    assert res.exit_code != 0
    assert "not found: export it with `wildnav models export" in res.output
    res = CliRunner().invoke(app, ["run", "--map", str(aliked_world_map), "--photos", str(aliked_flight[0]),
                                   "--out", str(tmp_path / "x.csv"), "--runtime", "tflite", "--no-progress"])
    assert res.exit_code != 0 and "--runtime must be one of auto, torch, onnx" in res.output


@pytest.mark.parametrize("runtime", ["auto"])
def test_auto_runtime_picks_onnx_where_exported(aliked_world_map: Path, onnx_dir: Path, runtime: str):
    _, note = build_localizer(aliked_world_map, "aliked", runtime=runtime, onnx_dir=onnx_dir)
    assert "runtime onnx" in note


def test_openvino_runtime_gives_the_onnx_runtime_fixes(fixes_by_runtime: Callable[[str], Fixes]):
    """OpenVINO on the same exported models: the same fixes as ONNX Runtime (so as torch, above)."""
    pytest.importorskip("openvino")
    onnx_fixes = fixes_by_runtime("onnx")
    ov_fixes = fixes_by_runtime("openvino")
    assert {n: v[0] for n, v in ov_fixes.items()} == {n: v[0] for n, v in onnx_fixes.items()}
    for name, (status, lat, lon, sigma) in onnx_fixes.items():
        if status == "fix":
            _, lat2, lon2, sigma2 = ov_fixes[name]
            assert distance_m(lon, lat, lon2, lat2) < 0.1, name
            assert abs(sigma2 - sigma) <= 0.05 * sigma, name


def test_openvino_session_returns_copies_in_graph_order(onnx_dir: Path):
    """An OpenVINO session answers like an ONNX Runtime one: the same outputs, in the same order, and each call's
    arrays its own (the infer request reuses its buffers)."""
    pytest.importorskip("openvino")
    import numpy as np

    from wildnav.features.onnx_models import session

    path = onnx_dir / "aliked-n16.onnx"
    ort_s, ov_s = session(path, threads=2), session(path, threads=2, backend="openvino")
    rng = np.random.default_rng(1)
    a, b = (rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for _ in range(2))
    first = ov_s.run(None, {"image": a})
    second = ov_s.run(None, {"image": b})
    for got, want in zip(first, ort_s.run(None, {"image": a}), strict=True):
        assert got.shape == want.shape
        assert np.abs(got - want).max() <= 1e-4 * max(1.0, float(np.abs(want).max()))
    assert not np.shares_memory(first[0], second[0])
