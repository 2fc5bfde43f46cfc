"""The companion-computer install: a fresh venv with only ``pip install wildnav[flight]`` flies a bundle packed with
its ONNX models (``tilegen pack``), has no torch at all, and gives the torch runtime's fixes.

The venv is made once per session (about a minute: pip takes the wheels from its cache or the package index) from a
copy of the package sources, with ``constraints.txt`` so that it gets the versions of the development venv.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT
from wildnav.geo import distance_m

SOURCES = ("pyproject.toml", "README.md", "wildnav", "tilegen")


@pytest.fixture(scope="session")
def flight_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A venv with ``wildnav[flight]`` installed (not editable) from a copy of the sources."""
    base = tmp_path_factory.mktemp("flight_extra")
    src = base / "src"
    src.mkdir()
    for name in SOURCES:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        elif p.is_file():
            shutil.copy2(p, src / name)
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    env = {**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1", "PIP_NO_INPUT": "1"}
    res = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "-c",
                          str(ROOT / "constraints.txt"), f"{src}[flight]"],
                         capture_output=True, text=True, timeout=1200, env=env)  # fmt: skip
    assert res.returncode == 0, f"pip install wildnav[flight] failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return venv


def _rows(path: Path) -> dict[str, dict[str, str]]:
    with path.open() as fh:
        return {r["filename"]: r for r in csv.DictReader(fh)}


def test_flight_extra_flies_a_bundle_without_torch(flight_venv: Path, flight_bundle: Path,
                                                   aliked_world_map: Path, aliked_flight: list[Path],
                                                   tmp_path: Path):
    py = flight_venv / "bin" / "python"
    probe = subprocess.run([str(py), "-c", "import importlib.util as u, json; print(json.dumps({m: u.find_spec(m) "
                            "is not None for m in ('torch', 'kornia', 'onnxruntime', 'pymavlink', 'wildnav')}))"],
                           capture_output=True, text=True, timeout=120, check=True)  # fmt: skip
    assert json.loads(probe.stdout) == {"torch": False, "kornia": False, "onnxruntime": True, "pymavlink": True,
                                        "wildnav": True}  # fmt: skip

    # the README's flight command, as the console script, defaults only
    env = {**os.environ, "WILDNAV_MODEL_DIR": str(tmp_path / "models")}
    env.pop("WILDNAV_ONNX_DIR", None)
    photos = aliked_flight[0].parent
    out = tmp_path / "flight.csv"
    res = subprocess.run([str(flight_venv / "bin" / "wildnav"), "run", "--map", str(flight_bundle), "--photos",
                          str(photos), "--out", str(out), "--no-progress"],
                         capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert "runtime onnx" in res.stderr

    # in one process: torch and kornia never appear in sys.modules
    code = ("import sys, json\nfrom wildnav.cli import app\ntry:\n"
            f"    app({json.dumps(['run', '--map', str(flight_bundle), '--photos', str(photos), '--out', str(tmp_path / 'again.csv'), '--no-progress'])})\n"  # noqa: E501
            "except SystemExit as e:\n    assert not e.code, e.code\n"
            "print(json.dumps({m: m in sys.modules for m in ('torch', 'kornia', 'onnxruntime')}))\n")
    res2 = subprocess.run([str(py), "-c", code], capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert res2.returncode == 0, res2.stderr[-3000:]
    assert json.loads(res2.stdout.strip().splitlines()[-1]) == {"torch": False, "kornia": False, "onnxruntime": True}

    # the torch runtime on the map folder, in this (development) venv: the same fixes
    ref = tmp_path / "torch.csv"
    wildnav = str(Path(sys.executable).parent / "wildnav")
    res3 = subprocess.run([wildnav, "run", "--map", str(aliked_world_map), "--photos", str(photos), "--out",
                           str(ref), "--runtime", "torch", "--no-progress"],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)  # fmt: skip
    assert res3.returncode == 0, res3.stderr[-3000:]
    got, want = _rows(out), _rows(ref)
    assert set(got) == set(want)
    assert {n: r["status"] for n, r in got.items()} == {n: r["status"] for n, r in want.items()}
    fixes = [n for n, r in want.items() if r["status"] == "fix"]
    assert len(fixes) >= 3
    for n in fixes:
        a, b = got[n], want[n]
        d = distance_m(float(a["longitude"]), float(a["latitude"]), float(b["longitude"]), float(b["latitude"]))
        assert d < 0.1, (n, d)
        assert math.isclose(float(a["sigma_m"]), float(b["sigma_m"]), rel_tol=0.05, abs_tol=0.01), n


def test_flight_extra_without_models_is_one_error_line(flight_venv: Path, aliked_world_map: Path,
                                                       aliked_flight: list[Path], tmp_path: Path):
    """A map without ONNX models on a drone without torch: one line saying why and what to do."""
    env = {**os.environ, "WILDNAV_MODEL_DIR": str(tmp_path / "models")}
    env.pop("WILDNAV_ONNX_DIR", None)
    res = subprocess.run([str(flight_venv / "bin" / "wildnav"), "run", "--map", str(aliked_world_map), "--photos",
                          str(aliked_flight[0]), "--out", str(tmp_path / "x.csv"), "--no-progress"],
                         capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)  # fmt: skip
    assert res.returncode == 1
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, res.stderr[-2000:]
    assert "needs torch and kornia" in errors[0] and "tilegen pack" in errors[0]
    assert "Traceback" not in res.stderr
