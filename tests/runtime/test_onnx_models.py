"""The ONNX export and the ONNX Runtime extractor and matcher: metadata, refusals, and equality to torch."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from wildnav.errors import InvalidInputError, WeightsError
from wildnav.features import Features, get_extractor
from wildnav.features.onnx_models import LIGHTGLUE_WEIGHTS, OPSET, exported_files, read_meta
from wildnav.features.registry import resolve_conf
from wildnav.features.runtime import resolve_runtime
from wildnav.photos import load_photo


def _pair(a: Features, b: Features) -> tuple[np.ndarray, np.ndarray]:
    """For each keypoint of ``a``: the index of the nearest of ``b`` and its distance (px)."""
    d = np.linalg.norm(a.keypoints[:, None, :] - b.keypoints[None, :, :], axis=2)
    j = d.argmin(axis=1)
    return j, d[np.arange(len(a)), j]


@pytest.fixture(scope="module")
def tile_images(aliked_world_map: Path) -> list[np.ndarray]:
    return [load_photo(p)[0].copy() for p in sorted((aliked_world_map / "tiles").iterdir())[:3]]


def test_export_records_opset_axes_and_source_sha(onnx_dir: Path):
    from wildnav.features.onnx_export import export_models
    from wildnav.features.weights import require_weights, weights_sha256

    for key in ("aliked-n16", LIGHTGLUE_WEIGHTS):
        sha = weights_sha256(require_weights(key))
        for path in exported_files(onnx_dir, key):
            meta = read_meta(path)
            assert meta["opset"] == OPSET and meta["source_sha256"] == sha and meta["dynamic_axes"]
    dense = read_meta(onnx_dir / "aliked-n16.onnx")
    assert dense["dynamic_axes"]["image"] == {"0": "height", "1": "width"}
    assert read_meta(onnx_dir / LIGHTGLUE_WEIGHTS / "layer0.onnx")["dynamic_axes"]["desc1"] == {"1": "n"}
    reports = export_models(onnx_dir)  # up to date: kept, not exported again
    assert not any(r.exported for r in reports)


def test_export_with_another_source_sha_is_redone(onnx_dir: Path, tmp_path: Path):
    from wildnav.features.onnx_export import _up_to_date
    from wildnav.features.weights import require_weights, weights_sha256

    copy = tmp_path / "onnx"
    shutil.copytree(onnx_dir, copy)
    paths = exported_files(copy, "aliked-n16")
    sha = weights_sha256(require_weights("aliked-n16"))
    assert _up_to_date(paths, sha)
    meta_path = paths[0].with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    meta["source_sha256"] = "0" * 64
    meta_path.write_text(json.dumps(meta))
    assert not _up_to_date(paths, sha)
    meta_path.unlink()
    assert not _up_to_date(paths, sha)


def test_an_export_of_the_previous_format_is_read_and_exported_again(onnx_dir: Path, tmp_path: Path):
    from wildnav.features.onnx_export import _up_to_date
    from wildnav.features.onnx_models import EXPORT_FORMAT, READ_FORMATS
    from wildnav.features.weights import require_weights, weights_sha256

    copy = tmp_path / "onnx"
    shutil.copytree(onnx_dir, copy)
    paths = exported_files(copy, LIGHTGLUE_WEIGHTS)
    sha = weights_sha256(require_weights(LIGHTGLUE_WEIGHTS))
    meta_path = paths[0].with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    assert meta["format"] == EXPORT_FORMAT and _up_to_date(paths, sha)
    meta_path.write_text(json.dumps({**meta, "format": 3}))  # format 3: the attention in one piece, same outputs
    assert 3 in READ_FORMATS and read_meta(paths[0])["format"] == 3
    assert not _up_to_date(paths, sha)  # `wildnav models export` and `tilegen pack` make it format 4
    meta_path.write_text(json.dumps({**meta, "format": 2}))
    with pytest.raises(WeightsError, match="another format"):
        read_meta(paths[0])


def test_missing_or_corrupt_onnx_is_one_clear_error(onnx_dir: Path, tmp_path: Path):
    from wildnav.features.aliked_onnx import OnnxAlikedExtractor
    from wildnav.features.onnx_models import clear_sessions

    conf = resolve_conf("aliked")
    with pytest.raises(WeightsError, match=r"not found: export it with `wildnav models export --out") as err:
        OnnxAlikedExtractor("aliked", conf, "cpu", tmp_path / "nothing")
    assert "\n" not in str(err.value)
    broken = tmp_path / "broken"
    shutil.copytree(onnx_dir, broken)
    dense = broken / "aliked-n16.onnx"
    dense.write_bytes(dense.read_bytes()[: dense.stat().st_size // 3])
    clear_sessions()
    with pytest.raises(WeightsError, match=r"aliked-n16.onnx cannot be loaded .*export it again") as err:
        OnnxAlikedExtractor("aliked", conf, "cpu", broken)
    assert "\n" not in str(err.value)


def test_damaged_lightglue_layer_is_refused_before_the_flight(onnx_dir: Path, tmp_path: Path):
    """Layer sessions are made on first use; their files are checked against the recorded sha256 at once."""
    from wildnav.features.lightglue_onnx import OnnxLightGlueMatcher
    from wildnav.features.onnx_models import clear_sessions

    conf = resolve_conf("aliked")["matcher"]
    broken = tmp_path / "broken"
    shutil.copytree(onnx_dir, broken)
    clear_sessions()
    matcher = OnnxLightGlueMatcher(broken, conf)
    assert matcher._layers == {}  # nothing loaded yet
    layer = broken / LIGHTGLUE_WEIGHTS / "layer7.onnx"
    data = bytearray(layer.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte: ONNX Runtime might even load it
    layer.write_bytes(bytes(data))
    with pytest.raises(WeightsError, match=r"layer7.onnx is damaged .*export it again") as err:
        OnnxLightGlueMatcher(broken, conf)
    assert "\n" not in str(err.value)
    layer.unlink()
    with pytest.raises(WeightsError, match=r"layer7.onnx not found: export it with `wildnav models export --out"):
        OnnxLightGlueMatcher(broken, conf)


def test_runtime_resolution(onnx_dir: Path, tmp_path: Path):
    aliked, sift = resolve_conf("aliked"), resolve_conf("sift")
    assert resolve_runtime("auto", "aliked", aliked, onnx_dir) == "onnx"
    assert resolve_runtime("auto", "aliked", aliked, tmp_path) == "torch"  # nothing exported there
    assert resolve_runtime("auto", "sift", sift, onnx_dir) == "torch"
    assert resolve_runtime("torch", "aliked", aliked, onnx_dir) == "torch"
    with pytest.raises(InvalidInputError, match="has no ONNX models"):
        resolve_runtime("onnx", "sift", sift, onnx_dir)
    with pytest.raises(InvalidInputError, match="--runtime must be one of"):
        resolve_runtime("tensorrt", "aliked", aliked, onnx_dir)


def test_onnx_extractor_equals_torch(onnx_dir: Path, tile_images: list[np.ndarray]):
    torch_ext = get_extractor("aliked", threads=2)
    onnx_ext = get_extractor("aliked", threads=2, runtime="onnx", onnx_dir=onnx_dir)
    assert onnx_ext.runtime == "onnx" and onnx_ext.config_hash == torch_ext.config_hash
    assert onnx_ext.weights_sha256 == torch_ext.weights_sha256  # the map's caches accept its photos
    for image in tile_images:
        # before the int4 rounding: the same keypoints, scores and descriptors to float rounding
        kt, st, dt = torch_ext._detect(image)
        ko, so, do = onnx_ext._detect(image)
        assert len(kt) == len(ko) > 100
        d = np.linalg.norm(kt[:, None, :] - ko[None, :, :], axis=2)
        j = d.argmin(axis=1)
        assert d[np.arange(len(kt)), j].max() < 1e-3
        assert np.abs(st - so[j]).max() < 1e-3 and np.abs(dt - do[j]).max() < 1e-4
        # what the localizer sees: keypoints in original pixels, descriptors rounded to int4
        ft, fo = torch_ext.extract(image), onnx_ext.extract(image)
        j, dist = _pair(ft, fo)
        assert len(ft) == len(fo) and dist.max() < 1e-3
        rows_differing = (np.abs(ft.descriptors - fo.descriptors[j]).max(axis=1) > 0).mean()
        assert rows_differing < 0.05  # a component on a rounding boundary moves one int4 step
        assert np.abs(ft.descriptors - fo.descriptors[j]).max() < 0.02


def test_onnx_matcher_equals_torch(onnx_dir: Path, tile_images: list[np.ndarray]):
    import cv2

    torch_ext = get_extractor("aliked", threads=2)
    onnx_ext = get_extractor("aliked", threads=2, runtime="onnx", onnx_dir=onnx_dir)
    mt, mo = torch_ext.matcher(), onnx_ext.matcher()
    image = tile_images[0]
    h, w = image.shape[:2]
    rot = cv2.warpAffine(image, cv2.getRotationMatrix2D((w / 2, h / 2), 20.0, 0.9), (w, h))
    f0 = torch_ext.extract(image)
    for other in (rot, tile_images[1]):
        f1 = torch_ext.extract(other)
        a, b = mt.match(f0, f1), mo.match(f0, f1)
        pairs_t = {tuple(p) for p in a.indices.tolist()}
        pairs_o = {tuple(p) for p in b.indices.tolist()}
        assert pairs_t == pairs_o
        st, so = dict(zip(map(tuple, a.indices.tolist()), a.scores, strict=True)), dict(
            zip(map(tuple, b.indices.tolist()), b.scores, strict=True))
        assert all(abs(st[k] - so[k]) < 1e-4 for k in pairs_t)
    assert len(mt.match(f0, f0).indices) > 100 and mo.last_stop >= 1
    for n in (1, 2, 3, 5):  # fewer keypoints than the attention's query chunks: empty chunks
        tiny = Features(f0.keypoints[:n], f0.scores[:n], f0.descriptors[:n], f0.image_size)
        a, b = mt.match(tiny, f0), mo.match(tiny, f0)
        assert {tuple(p) for p in a.indices.tolist()} == {tuple(p) for p in b.indices.tolist()}
        assert np.allclose(np.sort(a.scores), np.sort(b.scores), atol=1e-4)
    empty = Features.empty((w, h), 128)
    assert len(mo.match(f0, empty).indices) == 0


def test_numpy_ranking_counts_equal_torch():
    from wildnav.localize.ranking import mutual_nn_counts_at, mutual_nn_counts_numpy

    rng = np.random.default_rng(0)
    photo = rng.normal(size=(300, 128)).astype(np.float32)
    photo /= np.linalg.norm(photo, axis=1, keepdims=True)
    stack = rng.normal(size=(7, 200, 128)).astype(np.float32)
    stack[:, :60] = photo[:60] + 0.05 * stack[:, :60]
    stack /= np.linalg.norm(stack, axis=2, keepdims=True)
    for ratio in (None, 0.8):
        expected = mutual_nn_counts_at(photo, stack, (0.0, 0.5, 0.9), chunk_elements=100_000, ratio=ratio)
        got = mutual_nn_counts_numpy(photo, stack, (0.0, 0.5, 0.9), chunk_elements=100_000, ratio=ratio)
        assert np.array_equal(expected, got) and expected[1].min() >= 50


@pytest.mark.parametrize(("threshold", "top_k"), [(0.2, -1), (0.0, 300), (0.99, -1)])
def test_numpy_keypoint_detection_equals_kornia_dkd(threshold: float, top_k: int):
    """NMS, threshold (with kornia's above-the-mean fallback), top-k and soft-argmax, on a smooth random score
    map: the same keypoints and scores as kornia's DKD."""
    import cv2
    import torch
    from kornia.feature.aliked.aliked import DKD

    from wildnav.features.aliked_onnx import detect

    rng = np.random.default_rng(1)
    score = cv2.GaussianBlur(rng.random((90, 130)).astype(np.float32), (0, 0), 1.5)
    score = (score - score.min()) / (score.max() - score.min()) * 0.6
    n_limit = 200
    dkd = DKD(radius=2, top_k=top_k, scores_th=threshold, n_limit=n_limit)
    with torch.no_grad():
        kt, st, _ = dkd(torch.from_numpy(score)[None, None])
    kn, sn = detect(score, 2, top_k, threshold, n_limit)
    kt, st = kt[0].numpy(), st[0].numpy()
    assert len(kn) == len(kt) > 10
    order_t, order_n = np.lexsort(kt.T), np.lexsort(kn.T)
    assert np.abs(kt[order_t] - kn[order_n]).max() < 1e-5
    assert np.abs(st[order_t] - sn[order_n]).max() < 1e-5


def test_cuda_without_its_provider_falls_back_to_the_cpu(caplog: pytest.LogCaptureFixture, monkeypatch):
    import onnxruntime as ort

    from wildnav.features.onnx_models import providers_for

    assert providers_for("cpu") == (["CPUExecutionProvider"], "cpu")
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CPUExecutionProvider"])
    with caplog.at_level("WARNING"):
        assert providers_for("cuda") == (["CPUExecutionProvider"], "cpu")
    assert "no CUDAExecutionProvider" in caplog.text
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    assert providers_for("cuda:1") == (["CUDAExecutionProvider", "CPUExecutionProvider"], "cuda:1")
    with caplog.at_level("WARNING"):  # no TensorRT in this build: CUDA on the same GPU
        assert providers_for("tensorrt:1") == (["CUDAExecutionProvider", "CPUExecutionProvider"], "cuda:1")
    assert "no TensorrtExecutionProvider" in caplog.text
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["TensorrtExecutionProvider", "CUDAExecutionProvider",
                                                                 "CPUExecutionProvider"])  # fmt: skip
    assert providers_for("tensorrt")[0][0] == "TensorrtExecutionProvider"
    for bad in ("tpu", "cuda:x"):
        with pytest.raises(InvalidInputError, match="device must be cpu, cuda"):
            providers_for(bad)
