"""SuperPoint with RANDOM weights of the official checkpoint layout: loading, shapes, NMS, borders, normalisation.

None of these tests measures accuracy (the official weights are not redistributable: non-commercial licence).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wildnav.errors import WeightsError
from wildnav.features import get_extractor
from wildnav.features.superpoint import SuperPointNet, nms, sample_descriptors

LAYERS = ("conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b", "convPa", "convPb", "convDa",
          "convDb")
SUPERPOINT_V1_KEYS = {f"{n}.{p}" for n in LAYERS for p in ("weight", "bias")}


@pytest.fixture(scope="module")
def random_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    net = SuperPointNet()
    path = tmp_path_factory.mktemp("sp") / "superpoint_v1_random.pth"
    torch.save(net.state_dict(), path)
    return path


def test_layout_matches_superpoint_v1_no_accuracy_tested():
    state = SuperPointNet().state_dict()
    assert set(state) == SUPERPOINT_V1_KEYS
    assert state["convPb.weight"].shape == (65, 256, 1, 1) and state["convDb.weight"].shape == (256, 256, 1, 1)
    assert state["conv1a.weight"].shape == (64, 1, 3, 3)


def test_random_weights_load_and_give_contract_shapes_no_accuracy_tested(random_checkpoint, texture):
    ext = get_extractor("superpoint", weights=random_checkpoint, overrides={"detection_threshold": 0.0001})
    feats = ext.extract(texture)
    n = len(feats)
    assert 0 < n <= ext.conf["max_keypoints"]
    assert feats.keypoints.shape == (n, 2) and feats.descriptors.shape == (n, 256) and feats.scores.shape == (n,)
    assert np.allclose(np.linalg.norm(feats.descriptors, axis=1), 1.0, atol=2e-3)
    assert np.all(np.diff(feats.scores) <= 0)
    border = ext.conf["remove_borders"]
    x, y = feats.keypoints[:, 0] - 0.5, feats.keypoints[:, 1] - 0.5  # back to model-input pixel centres
    assert x.min() >= border and y.min() >= border
    assert x.max() < texture.shape[1] - border and y.max() < texture.shape[0] - border
    m = ext.matcher().match(feats, feats)  # no LightGlue SuperPoint weights here: mutual NN + ratio
    assert len(m) > 0 and np.all(m.indices[:, 0] == m.indices[:, 1])


def test_weights_from_environment_variable_no_accuracy_tested(random_checkpoint, monkeypatch):
    monkeypatch.setenv("WILDNAV_SUPERPOINT_WEIGHTS", str(random_checkpoint))
    ext = get_extractor("superpoint")
    assert ext.weights_path == random_checkpoint and len(ext.weights_sha256) == 64


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_missing_or_wrong_weights_are_one_clear_error(tmp_path, monkeypatch):
    monkeypatch.delenv("WILDNAV_SUPERPOINT_WEIGHTS", raising=False)
    monkeypatch.setenv("WILDNAV_MODEL_DIR", str(tmp_path / "models"))
    with pytest.raises(WeightsError, match=r"superpoint_v1.pth not found.*WILDNAV_SUPERPOINT_WEIGHTS.*models fetch"):
        get_extractor("superpoint")
    wrong = tmp_path / "wrong.pth"
    torch.save({"conv1a.weight": torch.zeros(3, 3)}, wrong)
    with pytest.raises(WeightsError, match="wrong layout"):
        get_extractor("superpoint", weights=wrong)
    partial = tmp_path / "partial.pth"
    torch.save({k: v for k, v in SuperPointNet().state_dict().items() if not k.startswith("convD")}, partial)
    with pytest.raises(WeightsError, match="missing parameter"):
        get_extractor("superpoint", weights=partial)
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"\x80\x04not a checkpoint")
    with pytest.raises(WeightsError, match="cannot read weights"):
        get_extractor("superpoint", weights=junk)


def test_nms_keeps_separate_peaks_and_suppresses_neighbours_no_accuracy_tested():
    s = torch.zeros(1, 20, 20)
    s[0, 5, 5], s[0, 5, 7], s[0, 15, 15], s[0, 6, 14] = 1.0, 0.5, 0.8, 0.3
    out = nms(s, radius=4)[0]
    kept = {tuple(v) for v in torch.nonzero(out).tolist()}
    assert kept == {(5, 5), (15, 15), (6, 14)}  # (5,7) lies within 4 px of the stronger (5,5)
    assert torch.equal(nms(s, 0), s)


def test_descriptor_sampling_is_bilinear_and_normalised_no_accuracy_tested():
    dense = torch.zeros(1, 4, 3, 3)
    dense[0, 0, 1, 1] = 1.0  # coarse cell (1, 1) covers input pixels 8..15, centre 11.5
    dense[0, 1, 1, 2] = 1.0  # coarse cell (1, 2) centre x = 19.5
    d = sample_descriptors(torch.tensor([[11.5, 11.5], [15.5, 11.5]]), dense)
    assert torch.allclose(d[0], torch.tensor([1.0, 0, 0, 0]))
    assert torch.allclose(d[1], torch.tensor([0.5, 0.5, 0, 0]) / np.sqrt(0.5), atol=1e-6)
    assert torch.allclose(d.norm(dim=1), torch.ones(2))


def test_lightglue_superpoint_weights_are_used_when_present_no_accuracy_tested(random_checkpoint, texture, tmp_path,
                                                                               monkeypatch):
    """A random LightGlue checkpoint in the original (pre-rename) key layout is found in the user cache and loaded."""
    from kornia.feature import LightGlue

    from wildnav.features.matchers import LightGlueMatcher

    conf = {k: v for k, v in LightGlue.features["superpoint"].items() if k != "weights"}
    state = LightGlue(features=None, **conf).state_dict()
    old = {}
    for k, v in state.items():
        for part in ("self_attn", "cross_attn"):
            if k.startswith("transformers.") and f".{part}." in k:
                i = k.split(".")[1]
                k = k.replace(f"transformers.{i}.{part}", f"{part}.{i}")
        old[k] = v
    monkeypatch.setenv("WILDNAV_MODEL_DIR", str(tmp_path))
    torch.save(old, tmp_path / "superpoint_lightglue.pth")
    overrides = {"max_keypoints": 256, "detection_threshold": 0.0001}
    ext = get_extractor("superpoint", weights=random_checkpoint, overrides=overrides)
    matcher = ext.matcher()
    assert isinstance(matcher, LightGlueMatcher) and not matcher.model.training
    f = ext.extract(texture)
    assert len(f) == 256
    m = matcher.match(f, f)
    assert m.indices.ndim == 2 and m.indices.shape[1] == 2 and len(m.scores) == len(m)
