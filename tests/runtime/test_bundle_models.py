"""ONNX models in flight bundles: packed and checksummed like every member, verified, found by flight in a
``.wnav`` read in place (extracted once into the model cache) and in an unpacked bundle."""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import pytest

from tilegen.bundle import plan_bundle, unpack
from tilegen.verify import verify_bundle
from wildnav.errors import BundleError, InvalidInputError
from wildnav.features.onnx_models import LIGHTGLUE_FILES, MAP_MODELS_DIR, map_onnx_dir
from wildnav.mapformat import BundleFolder, MapFolder, parse_sums, sha256_file


def test_the_bundle_carries_every_model_with_its_checksum(flight_bundle: Path, onnx_dir: Path):
    with zipfile.ZipFile(flight_bundle) as z:
        info = json.loads(z.read("bundle.json"))
        sums = parse_sums(z.read("SHA256SUMS").decode())
        names = set(z.namelist())
    entry = info["models"]["onnx"]
    models = sorted(n for n in names if n.startswith(MAP_MODELS_DIR + "/"))
    # ALIKED's network and descriptor head, LightGlue's encoder, layers and assignment heads; each with its .json
    assert len(models) == entry["files"] == 2 * (2 + len(LIGHTGLUE_FILES))
    assert entry["source_sha256"].keys() == {"aliked-n16", "aliked_lightglue"}
    for n in models:
        assert sums[n] == sha256_file(onnx_dir / n[len(MAP_MODELS_DIR) + 1:]), n
    assert verify_bundle(flight_bundle)[1] == []


def test_flight_finds_the_models_of_a_bundle_file_and_of_an_unpacked_one(flight_bundle: Path, tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("WILDNAV_MODEL_DIR", str(tmp_path / "cache"))
    with BundleFolder(flight_bundle) as b:
        first = map_onnx_dir(b)
        assert first is not None and first.is_relative_to(tmp_path / "cache")
        stamp = (first / "aliked-n16.onnx").stat().st_mtime_ns
        assert map_onnx_dir(b) == first  # the second flight reuses the copy
        assert (first / "aliked-n16.onnx").stat().st_mtime_ns == stamp
        assert sha256_file(first / "aliked_lightglue" / "layer3.onnx") == b.sums[
            f"{MAP_MODELS_DIR}/aliked_lightglue/layer3.onnx"]
    folder = unpack(flight_bundle, tmp_path / "unpacked")
    assert map_onnx_dir(MapFolder(folder)) == folder / MAP_MODELS_DIR


def test_a_damaged_model_member_is_refused_by_name(flight_bundle: Path, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("WILDNAV_MODEL_DIR", str(tmp_path / "cache"))
    bad = tmp_path / "bad.wnav"
    shutil.copy(flight_bundle, bad)
    member = f"{MAP_MODELS_DIR}/aliked-n16.onnx"
    with zipfile.ZipFile(bad) as z:
        info = z.getinfo(member)
    offset = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra) + info.file_size // 2
    with open(bad, "r+b") as fh:  # one byte in the middle of a stored member
        fh.seek(offset)
        byte = fh.read(1)
        fh.seek(offset)
        fh.write(bytes([byte[0] ^ 0xFF]))
    with BundleFolder(bad) as b, pytest.raises(BundleError, match=r"aliked-n16\.onnx"):
        map_onnx_dir(b)
    assert not list((tmp_path / "cache").rglob("*.onnx"))  # nothing half-extracted stays
    assert any(p.member == member for p in verify_bundle(bad)[1])


def test_models_onnx_on_a_map_without_aliked_is_an_error(small_world_map: Path):
    with pytest.raises(InvalidInputError, match="has ONNX models"):
        plan_bundle(small_world_map, ["sift"], models="onnx")
    plan = plan_bundle(small_world_map, ["sift"])  # auto: nothing to add, no warning
    assert not any(m.name.startswith(MAP_MODELS_DIR) for m in plan.members)
    assert "models" not in plan.info.to_json()
