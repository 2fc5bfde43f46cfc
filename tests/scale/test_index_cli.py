"""``tilegen index`` on a real (small) map: SIFT caches built by ``tilegen build``, then indexed and refused stale."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tilegen.cli import app as tilegen_app
from wildnav.features import get_extractor
from wildnav.features.base import Features
from wildnav.features.tilestore import LazyTileFeatures
from wildnav.index import StaleIndexError, TileIndex, index_paths
from wildnav.localize import Prior
from wildnav.localize.factory import level_localizer
from wildnav.mapformat import load_map
from wildnav.prior import tiles_in_disc


def test_tilegen_index_builds_then_is_up_to_date_then_rebuilds_stale(small_world_map_copy: Path):
    sift_map = small_world_map_copy  # its index is deleted and a cache rewritten: a private copy of the map
    folder, manifest = load_map(sift_map)
    faiss_path, meta_path = index_paths(folder, "sift")
    assert faiss_path.is_file() and meta_path.is_file()  # `tilegen build --features sift` built it at the end
    faiss_path.unlink()
    runner = CliRunner()
    res = runner.invoke(tilegen_app, ["index", "--map", str(sift_map), "--extractor", "sift"])
    assert res.exit_code == 0, res.output
    assert faiss_path.is_file() and meta_path.is_file()
    ext = get_extractor("sift")
    index = TileIndex.load(folder, manifest, "sift", ext.config_hash)
    assert len(index) == len(manifest.tiles) >= 9
    res = runner.invoke(tilegen_app, ["index", "--map", str(sift_map), "--extractor", "sift"])
    assert res.exit_code == 0 and "up to date" in res.output
    # A recomputed cache (other content) makes the index stale: refused, then rebuilt by the command.
    from wildnav.features.cache import load_cache_file, save_features

    tile = manifest.tiles[0]
    path = folder.cache_path("sift", tile.id)
    feats, meta = load_cache_file(path)
    keep = slice(0, max(1, len(feats) // 2))
    save_features(path, Features(feats.keypoints[keep], feats.scores[keep], feats.descriptors[keep], feats.image_size),
                  meta | {"num_keypoints": len(feats.keypoints[keep])}, ext.conf["descriptor_dtype"])
    with pytest.raises(StaleIndexError, match="changed since"):
        TileIndex.load(folder, manifest, "sift", ext.config_hash)
    res = runner.invoke(tilegen_app, ["index", "--map", str(sift_map), "--extractor", "sift"])
    assert res.exit_code == 0 and "rebuilding" in res.output
    TileIndex.load(folder, manifest, "sift", ext.config_hash)
    # another codec: the settings differ, so the index is rebuilt with it; a codec FAISS does not know is one line
    assert TileIndex.load(folder, manifest, "sift", ext.config_hash).meta.factory.endswith(",SQ4")  # the default
    res = runner.invoke(tilegen_app, ["index", "--map", str(sift_map), "--extractor", "sift", "--codec", "SQ8"])
    assert res.exit_code == 0 and "rebuilding" in res.output, res.output
    index = TileIndex.load(folder, manifest, "sift", ext.config_hash)
    assert index.meta.settings["codec"] == "SQ8" and index.meta.factory.endswith(",SQ8")
    before = faiss_path.read_bytes()
    res = runner.invoke(tilegen_app, ["index", "--map", str(sift_map), "--extractor", "sift", "--codec", "SQ5"])
    assert res.exit_code != 0 and "not a FAISS codec" in res.output and res.output.count("error:") == 1
    assert faiss_path.read_bytes() == before  # the saved index is untouched


def test_prior_restricts_the_tiles_searched(small_world_map_copy: Path):
    sift_map = small_world_map_copy  # `tilegen index` may write its index: a private copy of the map
    folder, manifest = load_map(sift_map)
    ext = get_extractor("sift")
    runner = CliRunner()
    assert runner.invoke(tilegen_app, ["index", "--map", str(sift_map), "--extractor", "sift"]).exit_code == 0
    loc, note = level_localizer(folder, manifest, ext, True, {"index_exact_below": 4, "warm_up": False})
    ranker, feats = loc.ranker, loc.tile_features
    assert note.startswith("ranking: tile index") and isinstance(feats, LazyTileFeatures)
    target = manifest.tiles[len(manifest.tiles) // 2]
    photo = feats[target.id]
    # Cold start: the whole map is searched through the index.
    cold = ranker(photo, [t.id for t in manifest.tiles])
    assert ranker.last_searched == len(manifest.tiles) and cold[0].tile == target.id
    # A prior disc around the tile's centre: only the tiles meeting the disc are ranked.
    lat = float(np.mean([c[0] for c in target.corners.values()]))
    lon = float(np.mean([c[1] for c in target.corners.values()]))
    near = tiles_in_disc(manifest, Prior(lat, lon, 20.0))
    assert target.id in near and len(near) < len(manifest.tiles)
    ranked = ranker(photo, near)
    assert ranker.last_searched == len(near)
    assert {s.tile for s in ranked} <= set(near) and ranked[0].tile == target.id
    assert feats.reads <= len(manifest.tiles)  # each cache read at most once


def test_lazy_tile_features_keep_stored_descriptors_and_decode_equal(small_world_map: Path):
    """The LRU keeps the descriptors as stored; each access gives what a decoding read gives."""
    from wildnav.features.cache import read_tile_features

    folder, manifest = load_map(small_world_map)
    ext = get_extractor("sift")
    lazy = LazyTileFeatures(folder, manifest, ext, cache_tiles=3)
    tiles = manifest.tiles[:5]
    for tile in [*tiles, *tiles[-2:]]:  # five reads, then two from the LRU
        want = read_tile_features(folder, tile, ext)
        got = lazy[tile.id]
        assert got.descriptors.dtype == np.float32
        np.testing.assert_array_equal(got.descriptors, want.descriptors)
        np.testing.assert_array_equal(got.keypoints, want.keypoints)
    assert lazy.reads == 5
    stored = {f.descriptors.dtype for f in lazy._lru.values()}
    assert stored == {np.dtype(ext.conf["descriptor_dtype"])}


def test_index_lists_on_disk_or_in_memory_rank_alike(small_world_map: Path):
    from wildnav.errors import InvalidInputError
    from wildnav.index.ondisk import OnDiskLists
    from wildnav.localize import build_localizer
    from wildnav.localize.factory import index_config_for

    folder, manifest = load_map(small_world_map)
    rankers = {}
    for lists in ("disk", "memory"):
        loc, note = build_localizer(small_world_map, "sift", levels=False, index_lists=lists,
                                    index_exact_below=4, warm_up=False)  # fmt: skip
        assert note.startswith("ranking: tile index")
        rankers[lists] = loc.ranker
    assert isinstance(rankers["disk"].tile_index.index, OnDiskLists)
    assert not isinstance(rankers["memory"].tile_index.index, OnDiskLists)
    feats = LazyTileFeatures(folder, manifest, get_extractor("sift"))
    everything = [t.id for t in manifest.tiles]
    for tile in manifest.tiles[::4]:
        disk, memory = (rankers[k](feats[tile.id], everything) for k in ("disk", "memory"))
        assert [(s.tile, s.score) for s in disk] == [(s.tile, s.score) for s in memory]
        assert disk[0].tile == tile.id
    with pytest.raises(InvalidInputError, match="--index-lists 'ram'"):
        index_config_for("ram")
