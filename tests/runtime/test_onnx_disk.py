"""DISK on the ONNX runtime: the export, kornia's keypoint selection in numpy, equality to the torch extractor and
matcher, and a small DISK map localized on both runtimes (the same fixes) and packed with its models."""

from __future__ import annotations

import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from tests.runtime.runkit import Fixes, flight_fixes
from wildnav.features import get_extractor
from wildnav.features.onnx_models import LIGHTGLUE_FILES, MAP_MODELS_DIR, OPSET, exported_files, read_meta
from wildnav.features.registry import resolve_conf
from wildnav.features.runtime import resolve_runtime
from wildnav.geo import distance_m
from wildnav.localize import build_localizer, localize_file
from wildnav.photos import load_photo


@pytest.fixture(scope="module")
def disk_tiles(disk_world_map: Path) -> list[np.ndarray]:
    return [load_photo(p)[0].copy() for p in sorted((disk_world_map / "tiles").iterdir())[:3]]


def test_disk_export_records_opset_axes_and_source_sha(disk_onnx_dir: Path):
    from wildnav.features.onnx_export import export_models
    from wildnav.features.weights import require_weights, weights_sha256

    for key in ("disk-depth", "disk_lightglue"):
        sha = weights_sha256(require_weights(key))
        for path in exported_files(disk_onnx_dir, key):
            meta = read_meta(path)
            assert meta["opset"] == OPSET and meta["source_sha256"] == sha and meta["model"] == key
    meta = read_meta(disk_onnx_dir / "disk-depth.onnx")
    assert meta["dynamic_axes"]["image"] == {"0": "height", "1": "width"}
    assert meta["outputs"] == ["heatmap", "descriptors"]
    assert not any(r.exported for r in export_models(disk_onnx_dir, variants=("disk-depth",)))


def test_disk_runtime_resolution(disk_onnx_dir: Path, tmp_path: Path):
    disk = resolve_conf("disk-native")
    assert resolve_runtime("auto", "disk-native", disk, disk_onnx_dir) == "onnx"
    assert resolve_runtime("auto", "disk-native", disk, tmp_path) == "torch"  # nothing exported there
    gray = resolve_conf("disk", {"grayscale": True})
    assert resolve_runtime("auto", "disk", gray, disk_onnx_dir) == "torch"


@pytest.mark.parametrize(("n", "window", "threshold"), [(None, 5, 0.0), (40, 5, 0.0), (40, 3, 0.3), (1000, 5, 0.0)])
def test_numpy_heatmap_keypoints_equal_kornia(n: int | None, window: int, threshold: float):
    """Strict maxima, the threshold and the top-n cut with ties at the cut taken in raster order: kornia's
    keypoints and scores, on a heatmap quantised so that many maxima tie."""
    import cv2
    import torch
    from kornia.feature.disk.detector import heatmap_to_keypoints as kornia_keypoints

    from wildnav.features.disk_onnx import heatmap_keypoints

    rng = np.random.default_rng(3)
    heat = cv2.GaussianBlur(rng.random((70, 90)).astype(np.float32), (0, 0), 1.2)
    heat = np.round((heat - heat.mean()) / heat.std() * 4) / 4  # steps of 0.25: ties everywhere
    (kt,) = kornia_keypoints(torch.from_numpy(heat)[None, None], n=n, window_size=window, score_threshold=threshold)
    idx, scores = heatmap_keypoints(heat, n, window, threshold)
    xy = np.stack([idx % heat.shape[1], idx // heat.shape[1]], axis=1)
    assert len(xy) > 10 and (n is None or len(xy) <= n)
    assert np.array_equal(xy, kt.xys.numpy()) and np.array_equal(scores, kt.detection_logp.numpy())


def test_onnx_disk_extractor_equals_torch(disk_onnx_dir: Path, disk_tiles: list[np.ndarray]):
    torch_ext = get_extractor("disk", threads=2)
    onnx_ext = get_extractor("disk", threads=2, runtime="onnx", onnx_dir=disk_onnx_dir)
    assert onnx_ext.runtime == "onnx" and onnx_ext.config_hash == torch_ext.config_hash
    assert onnx_ext.weights_sha256 == torch_ext.weights_sha256  # the map's caches accept its photos
    for image in (*disk_tiles, disk_tiles[0][:203, :301]):  # and a size that is no multiple of 16
        kt, st, dt = torch_ext._detect(image)
        ko, so, do = onnx_ext._detect(image)
        assert len(kt) > 100 and np.array_equal(kt, ko)  # the same integer pixels, in the same order
        assert np.abs(st - so).max() <= 1e-5 * np.abs(st).max() + 1e-4
        assert np.abs(dt - do).max() < 1e-4
        # keypoints in original pixels (sorted by score: near-equal scores may swap), descriptors rounded to int8
        ft, fo = torch_ext.extract(image), onnx_ext.extract(image)
        at, ao = np.lexsort(ft.keypoints.T), np.lexsort(fo.keypoints.T)
        assert np.array_equal(ft.keypoints[at], fo.keypoints[ao])
        assert np.abs(ft.descriptors[at] - fo.descriptors[ao]).max() <= 1.0 / 127 + 1e-6  # at most one int8 step


def test_onnx_disk_matcher_equals_torch(disk_onnx_dir: Path, disk_tiles: list[np.ndarray]):
    import cv2

    torch_ext = get_extractor("disk", threads=2)
    onnx_ext = get_extractor("disk", threads=2, runtime="onnx", onnx_dir=disk_onnx_dir)
    mt, mo = torch_ext.matcher(), onnx_ext.matcher()
    image = disk_tiles[0]
    h, w = image.shape[:2]
    rot = cv2.warpAffine(image, cv2.getRotationMatrix2D((w / 2, h / 2), 15.0, 0.9), (w, h))
    f0 = torch_ext.extract(image)
    for other in (rot, disk_tiles[1]):
        f1 = torch_ext.extract(other)
        a, b = mt.match(f0, f1), mo.match(f0, f1)
        st = dict(zip(map(tuple, a.indices.tolist()), a.scores, strict=True))
        so = dict(zip(map(tuple, b.indices.tolist()), b.scores, strict=True))
        assert st.keys() == so.keys()
        assert all(abs(st[k] - so[k]) < 1e-4 for k in st)
    assert len(mt.match(f0, torch_ext.extract(rot)).indices) > 30


@pytest.fixture(scope="module")
def disk_fixes(disk_world_map: Path, aliked_flight: list[Path], disk_onnx_dir: Path) -> Callable[[str], Fixes]:
    cache: dict[str, Fixes] = {}

    def get(runtime: str) -> Fixes:
        if runtime not in cache:
            cache[runtime] = flight_fixes(disk_world_map, "disk", aliked_flight, runtime, disk_onnx_dir)
        return cache[runtime]

    return get


def test_disk_map_on_onnx_gives_the_torch_fixes(disk_fixes: Callable[[str], Fixes]):
    torch_fixes, onnx_fixes = disk_fixes("torch"), disk_fixes("onnx")
    assert sum(s == "fix" for s, *_ in torch_fixes.values()) >= 3
    assert {n: v[0] for n, v in onnx_fixes.items()} == {n: v[0] for n, v in torch_fixes.items()}
    for name, (status, lat, lon, sigma) in torch_fixes.items():
        if status == "fix":
            _, lat2, lon2, sigma2 = onnx_fixes[name]
            assert distance_m(lon, lat, lon2, lat2) < 0.1, name
            assert abs(sigma2 - sigma) <= 0.05 * sigma, name


def test_auto_runtime_flies_a_disk_map_on_onnx(disk_world_map: Path, disk_onnx_dir: Path):
    _, note = build_localizer(disk_world_map, "disk", runtime="auto", onnx_dir=disk_onnx_dir)
    assert "runtime onnx" in note


def test_pack_carries_the_disk_models_only(disk_world_map: Path, disk_onnx_dir: Path, aliked_flight: list[Path],
                                           tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """``tilegen pack`` of a DISK map packs DISK's U-Net and its LightGlue (not ALIKED's), and a flight of the bundle
    runs on them."""
    from typer.testing import CliRunner

    from tilegen.cli import app as tilegen_app

    bundle = tmp_path / "disk.wnav"
    res = CliRunner().invoke(tilegen_app, ["pack", str(disk_world_map), "--out", str(bundle), "--extractor", "disk",
                                           "--onnx-dir", str(disk_onnx_dir), "--no-load-check"])  # fmt: skip
    assert res.exit_code == 0, res.output
    with zipfile.ZipFile(bundle) as z:
        models = {n[len(MAP_MODELS_DIR) + 1:] for n in z.namelist() if n.startswith(MAP_MODELS_DIR + "/")}
    assert len(models) == 2 * (1 + len(LIGHTGLUE_FILES))
    assert {"disk-depth.onnx", "disk-depth.json", "disk_lightglue/layer8.onnx"} <= models
    assert not any(m.startswith("aliked") for m in models)
    monkeypatch.setenv("WILDNAV_MODEL_DIR", str(tmp_path / "cache"))
    loc, note = build_localizer(bundle, "disk", runtime="onnx")
    assert "runtime onnx" in note
    assert localize_file(loc, aliked_flight[0]).status == "fix"


def test_openvino_disk_gives_the_onnx_runtime_keypoints(disk_onnx_dir: Path, disk_tiles: list[np.ndarray]):
    pytest.importorskip("openvino")
    onnx_ext = get_extractor("disk", threads=2, runtime="onnx", onnx_dir=disk_onnx_dir)
    ov_ext = get_extractor("disk", threads=2, runtime="openvino", onnx_dir=disk_onnx_dir)
    assert ov_ext.runtime == "openvino"
    ko, so, do = onnx_ext._detect(disk_tiles[1])
    kv, sv, dv = ov_ext._detect(disk_tiles[1])
    assert np.array_equal(ko, kv) and np.abs(do - dv).max() < 1e-4
    assert np.abs(so - sv).max() <= 1e-5 * np.abs(so).max() + 1e-4


def test_missing_disk_models_name_the_export_command(tmp_path: Path):
    from wildnav.errors import WeightsError
    from wildnav.features.disk_onnx import OnnxDiskExtractor
    from wildnav.features.lightglue_onnx import OnnxLightGlueMatcher

    conf = resolve_conf("disk")
    with pytest.raises(WeightsError, match=r"disk-depth\.onnx not found: export it with `wildnav models export --out "
                       r".*nothing --variant disk`"):  # fmt: skip
        OnnxDiskExtractor("disk", conf, "cpu", tmp_path / "nothing")
    with pytest.raises(WeightsError, match=r"disk_lightglue/encode\.onnx not found: .*nothing --variant disk`"):
        OnnxLightGlueMatcher(tmp_path / "nothing", conf["matcher"])
