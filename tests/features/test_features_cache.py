"""Per-tile feature caches: bit-exact round trips, refusal of foreign caches, corruption detection."""

from __future__ import annotations

import json

import numpy as np
import pytest

from wildnav.errors import CacheCorruptError, CacheMismatchError, ImageReadError
from wildnav.features import get_extractor
from wildnav.features.base import Features
from wildnav.features.cache import (
    CacheMissingError,
    load_cache_file,
    load_map_features,
    read_tile_features,
    update_features_summary,
    verify_caches,
    write_tile_features,
)
from wildnav.features.precision import round_descriptors


def _equal(a, b):
    assert a.image_size == b.image_size
    for name in ("keypoints", "scores", "descriptors"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name


def test_cache_round_trip_is_bit_exact(map_factory, aliked):
    folder, manifest = map_factory()
    tile = manifest.tiles[0]
    path = write_tile_features(folder, tile, aliked)
    assert path == folder.cache_path("aliked", tile.id) and path.is_file()
    cached = read_tile_features(folder, tile, aliked)
    fresh = aliked.extract(*_tile_image(folder, tile))  # int8 precision (a photo's); the cache keeps 4 bits
    _equal(cached, Features(fresh.keypoints, fresh.scores, round_descriptors(fresh.descriptors, "int4"),
                            fresh.image_size))
    assert tile.keypoints["aliked"] == len(cached) > 50
    _, meta = load_cache_file(path)
    assert meta["config_hash"] == aliked.config_hash and meta["tile_sha256"] == tile.sha256
    assert meta["weights_sha256"] == aliked.weights_sha256 and len(aliked.weights_sha256) == 64
    assert meta["conf"] == aliked.conf and meta["extractor"] == "aliked"
    with np.load(path, allow_pickle=False) as z:
        assert z["descriptors"].dtype == np.uint8 and z["descriptors"].shape == (len(cached), 64)  # int4


def _tile_image(folder, tile):
    from wildnav.features.cache import read_tile_image

    return read_tile_image(folder, tile)


def test_masked_pixels_get_no_keypoints(map_factory, sift):
    folder, manifest = map_factory()
    tile = manifest.tiles[-1]  # right half is nodata
    write_tile_features(folder, tile, sift)
    feats = read_tile_features(folder, tile, sift)
    assert len(feats) > 20
    assert feats.keypoints[:, 0].max() < tile.width / 2 - sift.conf["mask_margin"] + 1
    # an image passed in without a mask: the tile's own mask is still applied
    image, _ = _tile_image(folder, tile)
    write_tile_features(folder, tile, sift, image)
    _equal(read_tile_features(folder, tile, sift), feats)


def test_uniform_tile_gives_an_empty_valid_cache(map_factory, aliked, sift):
    folder, manifest = map_factory(uniform=("r0000_c0000",))
    tile = manifest.tile("r0000_c0000")
    for ext in (aliked, sift):
        write_tile_features(folder, tile, ext)
        feats = read_tile_features(folder, tile, ext)
        assert len(feats) == 0 and feats.descriptors.shape == (0, 128) and feats.keypoints.shape == (0, 2)
        assert len(ext.matcher().match(feats, feats)) == 0


def test_mismatched_configuration_weights_or_tile_is_refused(map_factory, sift):
    folder, manifest = map_factory()
    tile = manifest.tiles[0]
    write_tile_features(folder, tile, sift)
    other = get_extractor("sift", overrides={"max_keypoints": 500})
    with pytest.raises(CacheMismatchError, match=r"another configuration.*tilegen features --map .* --extractor sift"):
        read_tile_features(folder, tile, other)
    tile.sha256 = "0" * 64
    with pytest.raises(CacheMismatchError, match="another version of tile"):
        read_tile_features(folder, tile, sift)
    with pytest.raises(CacheMissingError, match="has no sift feature cache"):
        read_tile_features(folder, manifest.tiles[1], sift)


def test_weights_mismatch_is_refused(map_factory, sift, monkeypatch):
    folder, manifest = map_factory()
    tile = manifest.tiles[0]
    write_tile_features(folder, tile, sift)
    monkeypatch.setattr(sift, "weights_sha256", "f" * 64)
    with pytest.raises(CacheMismatchError, match="other weights"):
        read_tile_features(folder, tile, sift)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "flip", "drop_key"])
def test_corrupt_cache_is_detected_never_half_used(map_factory, sift, damage):
    folder, manifest = map_factory()
    tile = manifest.tiles[0]
    path = write_tile_features(folder, tile, sift)
    data = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(b"not a zip file at all")
    elif damage == "flip":
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        np.savez(path, **arrays)
        raw = bytearray(path.read_bytes())
        i = raw.find(arrays["descriptors"].tobytes()[:32]) + 40
        raw[i] ^= 0xFF
        path.write_bytes(bytes(raw))
    else:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files if k != "scores"}
        np.savez(path, **arrays)
    with pytest.raises(CacheCorruptError, match=r"tilegen features"):
        read_tile_features(folder, tile, sift)
    problems = verify_caches(folder, manifest)
    assert [p.kind for p in problems] == ["corrupt"]


def test_load_map_features_and_verify(map_factory, sift):
    folder, manifest = map_factory(rows=2, cols=2)
    for tile in manifest.tiles:
        write_tile_features(folder, tile, sift)
    update_features_summary(folder, manifest, sift)
    saved = json.loads(folder.manifest_path.read_text())
    summary = saved["features"]["sift"]
    assert summary["tiles_cached"] == 4 and summary["config_hash"] == sift.config_hash
    assert saved["tiles"][0]["keypoints"]["sift"] == manifest.tiles[0].keypoints["sift"] > 0
    feats = load_map_features(folder, manifest, sift)
    assert sorted(feats) == [t.id for t in manifest.tiles]
    assert verify_caches(folder, folder.load()) == []
    folder.cache_path("sift", manifest.tiles[1].id).unlink()
    (folder.features_dir("sift") / "r0009_c0009.npz").write_bytes(b"x")
    kinds = sorted(p.kind for p in verify_caches(folder, folder.load()))
    assert kinds == ["missing", "orphan"]
    with pytest.raises(CacheMissingError):
        load_map_features(folder, manifest, sift)


def test_unreadable_tile_is_an_image_read_error(map_factory, sift):
    folder, manifest = map_factory()
    folder.tile_path(manifest.tiles[0]).write_bytes(b"broken tiff")
    with pytest.raises(ImageReadError, match="cannot read tile"):
        write_tile_features(folder, manifest.tiles[0], sift)
