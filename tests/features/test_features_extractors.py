"""Real weights on real texture: ALIKED and DISK (+ LightGlue) and SIFT recover a known homography."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import rasterio
from rasterio.windows import Window

from wildnav.errors import InvalidInputError
from wildnav.features import get_extractor
from wildnav.features.synthetic import check_homography, warp_homography, warped_copy


def _contract(ext, feats, image):
    h, w = image.shape[:2]
    n = len(feats)
    assert feats.image_size == (w, h)
    assert feats.keypoints.dtype == np.float32 and feats.keypoints.shape == (n, 2)
    assert feats.descriptors.dtype == np.float32 and feats.descriptors.shape == (n, ext.descriptor_dim)
    assert feats.scores.shape == (n,) and np.all(np.diff(feats.scores) <= 0)
    assert np.all(feats.keypoints >= 0) and np.all(feats.keypoints[:, 0] < w) and np.all(feats.keypoints[:, 1] < h)
    assert np.allclose(np.linalg.norm(feats.descriptors, axis=1), 1.0, atol=2e-3)


@pytest.mark.parametrize("name", ["aliked", "disk", "sift"])
def test_warped_copy_homography_centre_error_below_2px(name, request, texture, warped):
    ext = request.getfixturevalue(name)
    image1, true_h = warped
    f0, f1 = ext.extract(texture), ext.extract(image1)
    _contract(ext, f0, texture)
    matches = ext.matcher().match(f0, f1)
    check = check_homography(f0, f1, matches, true_h)
    assert check.inliers >= 30, check
    assert check.centre_error_px < 2.0, check


def test_keypoints_are_in_original_pixels_when_resized(sift, texture):
    """An image larger than max_side is resized for the model; keypoints come back in its own pixels."""
    ext = get_extractor("sift", overrides={"max_side": 240})
    small = ext.extract(texture)  # detected at 240 px wide, reported in 480-px coordinates
    assert small.image_size == (480, 400) and small.keypoints[:, 0].max() > 300
    full = sift.extract(texture)
    m = sift.matcher().match(small, full)
    d = np.linalg.norm(small.keypoints[m.indices[:, 0]] - full.keypoints[m.indices[:, 1]], axis=1)
    assert len(m) > 10 and np.median(d) < 1.5


def test_models_load_once_per_process(aliked):
    assert get_extractor("aliked", threads=2) is aliked
    assert aliked.matcher() is aliked.matcher()
    assert not aliked.model.training


def test_cuda_request_falls_back_to_cpu_with_a_message(caplog):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with caplog.at_level(logging.WARNING):
        ext = get_extractor("sift", device="cuda")
    assert ext.device == "cpu" and "falling back to CPU" in caplog.text
    with pytest.raises(InvalidInputError, match="device must be cpu or cuda"):
        get_extractor("sift", device="tpu")


def test_bad_images_are_clear_errors(sift):
    with pytest.raises(InvalidInputError, match="HxWx3 uint8"):
        sift.extract(np.zeros((100, 100, 3), np.float32))
    with pytest.raises(InvalidInputError, match="too small"):
        sift.extract(np.zeros((8, 8, 3), np.uint8))
    assert len(sift.extract(np.full((100, 120, 3), 7, np.uint8))) == 0


@pytest.mark.shared_data
@pytest.mark.parametrize(("name", "raster"), [
    ("aliked", "5b90f92da0d7280005fab355_4310.tif"),  # town, EPSG:3395
    ("aliked", "OSBS_029.tif"),  # forest, UTM 17N
    ("disk", "5b90f92da0d7280005fab355_4310.tif"),
])
def test_real_orthophoto_warped_copy(name, raster, request, shared_data):
    path = shared_data / "rasters" / raster
    if not path.is_file():
        pytest.skip(f"{path} not present")
    with rasterio.open(path) as ds:
        w, h = min(480, ds.width), min(400, ds.height)
        window = Window((ds.width - w) // 2, (ds.height - h) // 2, w, h)
        image = np.ascontiguousarray(np.transpose(ds.read([1, 2, 3], window=window), (1, 2, 0)))
    ext = request.getfixturevalue(name)
    true_h = warp_homography(w, h, angle_deg=-30.0, scale=0.9, perspective=1.5e-4)
    f0, f1 = ext.extract(image), ext.extract(warped_copy(image, true_h, gain=0.85, bias=-5.0))
    check = check_homography(f0, f1, ext.matcher().match(f0, f1), true_h)
    assert check.inliers >= 30 and check.centre_error_px < 2.0, check


def test_thread_count_from_option_or_environment(monkeypatch):
    import torch

    from wildnav.features import configure_threads

    before = torch.get_num_threads()
    try:
        monkeypatch.setenv("WILDNAV_NUM_THREADS", "1")
        assert configure_threads() == 1 and torch.get_num_threads() == 1
        assert configure_threads(2) == 2 and torch.get_num_threads() == 2
        monkeypatch.setenv("WILDNAV_NUM_THREADS", "many")
        with pytest.raises(InvalidInputError, match="WILDNAV_NUM_THREADS"):
            configure_threads()
    finally:
        torch.set_num_threads(before)
