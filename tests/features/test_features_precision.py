"""int8 and int4 cache descriptors: encoding, round trips, and caches of a higher precision read, refused, converted."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.features.featkit import make_map
from tilegen.cli import app as tilegen_app
from wildnav.errors import CacheCorruptError, CacheMismatchError
from wildnav.features import get_extractor
from wildnav.features.cache import (
    CacheConvertibleError,
    cache_status,
    load_cache_file,
    read_tile_features,
    update_features_summary,
    verify_caches,
    write_tile_features,
)
from wildnav.features.precision import (
    decode_descriptors,
    encode_descriptors,
    extraction_precision,
    round_descriptors,
    stored_precision,
)


def _unit(n: int, d: int = 128, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_int8_encoding_is_close_unit_norm_and_idempotent():
    d = _unit(500)
    q = encode_descriptors(d, "int8")
    assert q.dtype == np.int8 and q.shape == d.shape and np.abs(q).max(axis=1).min() == 127
    back = decode_descriptors(q)
    assert back.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-6)
    assert (back * d).sum(axis=1).min() > 0.999  # cosine to the float32 original
    r = round_descriptors(d, "int8")
    assert np.array_equal(round_descriptors(r, "int8"), r)  # re-encoding what a cache gives back changes nothing
    # a float16 cache converted to int8 == int8 straight from the extractor's float32 (no double rounding)
    assert np.array_equal(round_descriptors(d.astype(np.float16).astype(np.float32), "int8"), r)
    # degenerate rows and sets: all-zero stays zero, empty stays empty
    z = round_descriptors(np.zeros((2, 128), np.float32), "int8")
    assert z.shape == (2, 128) and not z.any()
    assert round_descriptors(np.zeros((0, 128), np.float32), "int8").shape == (0, 128)
    with pytest.raises(ValueError, match="int8, float16, float32"):
        encode_descriptors(d, "uint8")


def test_int4_packs_two_codes_a_byte_and_is_the_int8_code_requantized():
    d = _unit(500, seed=1)
    q = encode_descriptors(d, "int4")
    assert q.dtype == np.uint8 and q.shape == (500, 64) and stored_precision(q) == "int4"
    codes = np.stack([(q >> 4).astype(int) - 8, (q & 15).astype(int) - 8], axis=2).reshape(500, 128)
    assert codes.min() >= -7 and codes.max() <= 7 and (np.abs(codes).max(axis=1) == 7).all()  # peak -> 7
    back = decode_descriptors(q)
    assert back.dtype == np.float32 and back.shape == (500, 128)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-6)
    cos = (back * d).sum(axis=1)
    assert cos.mean() > 0.99 and cos.min() > 0.98  # measured on real ALIKED descriptors: mean 0.993
    np.testing.assert_allclose(back, codes / np.linalg.norm(codes, axis=1, keepdims=True), atol=1e-7)
    r = round_descriptors(d, "int4")
    assert np.array_equal(round_descriptors(r, "int4"), r)  # re-encoding a cache's descriptors changes nothing
    # an int8 (or float16) cache converted to int4 == int4 straight from the extractor's float32
    assert np.array_equal(encode_descriptors(round_descriptors(d, "int8"), "int4"), q)
    assert np.array_equal(encode_descriptors(d.astype(np.float16).astype(np.float32), "int4"), q)
    # a code is rounded half away from zero in integers: the int8 code 9 of a peak 127 is 9*7/127 = 0.496 -> 0
    q8 = np.zeros((1, 128), np.float32)
    q8[0, :3] = [127, 9, -10]  # -10*7/127 = -0.551 -> -1
    c = decode_descriptors(encode_descriptors(q8 / np.linalg.norm(q8), "int4"))
    np.testing.assert_allclose(c[0, :3] * np.linalg.norm([7, 0, -1]), [7, 0, -1], atol=1e-6)
    assert not c[0, 3:].any()
    z = round_descriptors(np.zeros((2, 128), np.float32), "int4")
    assert z.shape == (2, 128) and not z.any()
    assert round_descriptors(np.zeros((0, 128), np.float32), "int4").shape == (0, 128)
    with pytest.raises(ValueError, match="even dimension"):
        encode_descriptors(_unit(3, d=7), "int4")
    # photos are matched at int8 against int4 caches; every other precision extracts at its own
    assert [extraction_precision(p) for p in ("int4", "int8", "float16")] == ["int8", "int8", "float16"]


def test_int8_caches_convert_to_int4_as_a_fresh_int4_extraction_writes_them(tmp_path):
    folder, manifest = make_map(tmp_path / "m", rows=1, cols=2)
    old = get_extractor("sift", threads=2)
    new = get_extractor("sift", threads=2, overrides={"descriptor_dtype": "int4"})
    for t in manifest.tiles:
        write_tile_features(folder, t, old)
    update_features_summary(folder, manifest, old)
    tile = manifest.tiles[0]
    with pytest.raises(CacheConvertibleError, match="holds int8 descriptors where configuration sift stores int4"):
        read_tile_features(folder, tile, new)
    from wildnav.features.cache import convert_tile_cache

    fresh_folder, fresh_manifest = make_map(tmp_path / "fresh", rows=1, cols=2)
    for t, ft in zip(manifest.tiles, fresh_manifest.tiles, strict=True):
        convert_tile_cache(folder, t, new)
        write_tile_features(fresh_folder, ft, new)
        conv = read_tile_features(folder, t, new)
        ref = read_tile_features(fresh_folder, ft, new)
        for key in ("keypoints", "scores", "descriptors"):
            assert np.array_equal(getattr(conv, key), getattr(ref, key)), key
        with np.load(folder.cache_path("sift", t.id)) as z:
            assert z["descriptors"].dtype == np.uint8 and z["descriptors"].shape == (len(conv), 64)
    # extraction itself (what a photo gets) rounds to int8, not to the caches' 4 bits
    from wildnav.features.cache import read_tile_image

    photo = new.extract(read_tile_image(folder, tile)[0]).descriptors
    assert np.array_equal(round_descriptors(photo, "int8"), photo)
    assert not np.array_equal(round_descriptors(photo, "int4"), photo)


def _old_map(tmp_path, name="m"):
    """A map whose sift caches are float16, as written before int8 became the registry's precision."""
    folder, manifest = make_map(tmp_path / name, rows=1, cols=2)
    old = get_extractor("sift", threads=2, overrides={"descriptor_dtype": "float16"})
    for t in manifest.tiles:
        write_tile_features(folder, t, old)
    update_features_summary(folder, manifest, old)
    return folder, manifest, old


def test_float16_caches_stay_readable_refused_by_int8_and_converted_without_extraction(tmp_path):
    folder, manifest, old = _old_map(tmp_path)
    new = get_extractor("sift", threads=2)
    assert new.conf["descriptor_dtype"] == "int8" and new.config_hash != old.config_hash
    tile = manifest.tiles[0]
    f16 = read_tile_features(folder, tile, old)  # the old format still reads (self-describing dtype)
    with np.load(folder.cache_path("sift", tile.id)) as z:
        assert z["descriptors"].dtype == np.float16
        assert np.array_equal(f16.descriptors, z["descriptors"].astype(np.float32))
    with pytest.raises(CacheConvertibleError, match=r"holds float16 descriptors where configuration sift stores int8"
                       r".*no re-extraction.*tilegen features --map .* --extractor sift`"):
        read_tile_features(folder, tile, new)
    assert cache_status(folder, tile, new) == "convertible"
    problems = verify_caches(folder, manifest)
    assert [p.tile for p in problems] == ["*"] and "converts their descriptors to int8, no re-extraction" in str(
        problems[0])

    r = CliRunner().invoke(tilegen_app, ["features", "--map", str(folder.root), "--extractor", "sift", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "0 tile(s) computed" in r.output and "0 kept, 2 converted to int8" in r.output
    assert verify_caches(folder, folder.load()) == []
    assert json.loads(folder.manifest_path.read_text())["features"]["sift"]["config_hash"] == new.config_hash

    # the converted caches are what a fresh int8 extraction of the same tiles writes, array for array
    fresh_folder, fresh_manifest = make_map(tmp_path / "fresh", rows=1, cols=2)
    for t, ft in zip(manifest.tiles, fresh_manifest.tiles, strict=True):
        write_tile_features(fresh_folder, ft, new)
        conv, meta = load_cache_file(folder.cache_path("sift", t.id))
        ref, ref_meta = load_cache_file(fresh_folder.cache_path("sift", ft.id))
        for key in ("keypoints", "scores", "descriptors"):
            assert np.array_equal(getattr(conv, key), getattr(ref, key)), key
        assert meta["converted_from"] == "float16" and meta["config_hash"] == ref_meta["config_hash"]
        with np.load(folder.cache_path("sift", t.id)) as z:
            assert z["descriptors"].dtype == np.int8
    # and an int8 cache is not "convertible" back to float16: that is another configuration
    with pytest.raises(CacheMismatchError, match="another configuration") as err:
        read_tile_features(folder, tile, old)
    assert not isinstance(err.value, CacheConvertibleError)


def test_a_cache_whose_descriptors_contradict_its_configuration_is_corrupt(tmp_path):
    folder, manifest, _ = _old_map(tmp_path)
    path = folder.cache_path("sift", manifest.tiles[0].id)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["metadata"]))
    meta["conf"]["descriptor_dtype"] = "int8"  # says int8, holds float16
    arrays["metadata"] = np.array(json.dumps(meta))
    np.savez(path, **arrays)
    with pytest.raises(CacheCorruptError, match="stores float16 descriptors where its configuration says int8"):
        load_cache_file(path)


def test_a_bundle_of_older_caches_is_refused_with_the_steps_that_fix_it(tmp_path, monkeypatch):
    """A bundle packed before a precision change: its caches cannot be converted in the read-only .wnav, so the
    message says to convert the map folder and pack it again."""
    from tilegen.bundle import pack
    from wildnav.features.registry import CONFS
    from wildnav.mapformat import BundleFolder

    folder, _, _ = _old_map(tmp_path)
    with monkeypatch.context() as m:
        m.setitem(CONFS["sift"], "descriptor_dtype", "float16")  # the wildnav that packed it
        pack(folder.root, tmp_path / "old.wnav", extractors=["sift"], tiles="none", measure=False)
    bundle = BundleFolder(tmp_path / "old.wnav")
    with pytest.raises(CacheConvertibleError, match=r"`tilegen features --map maps/NAME --extractor sift` on the "
                       r"map folder old\.wnav was packed from, then `tilegen pack` it again \(a bundle is read-only\)"):
        read_tile_features(bundle, bundle.load().tiles[0], get_extractor("sift", threads=2))
