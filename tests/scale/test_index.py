"""The global tile index: build/load round trip, ranking, and refusal of stale indexes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.scale.scalekit import make_map, read_cache, unit, write_cache
from wildnav.features.base import Features
from wildnav.index import IndexConfig, StaleIndexError, TileIndex, build_index, index_paths, load_or_build

CONF, HASH = "fake", "cafe0001"


def _photo_of(folder, tid: str, n: int = 120, noise: float = 0.15, seed: int = 5) -> Features:
    rng = np.random.default_rng(seed)
    f = read_cache(folder, tid)
    pick = rng.choice(len(f), n, replace=False)
    d = unit(f.descriptors[pick] + noise * rng.normal(size=(n, f.descriptors.shape[1])) / np.sqrt(32))
    distract = unit(rng.normal(size=(n, d.shape[1])))  # half the photo's features match nothing
    desc = np.concatenate([d, distract])
    return Features(np.zeros((2 * n, 2), np.float32), np.ones(2 * n, np.float32), desc, (640, 480))


def _build(folder, **cfg):
    manifest = folder.load()
    loader = lambda tile: read_cache(folder, tile.id)  # noqa: E731
    return manifest, loader, build_index(folder, manifest, CONF, HASH, loader=loader, config=IndexConfig(**cfg))


def test_round_trip_and_rank(small_map):
    manifest, _, meta = _build(small_map)
    faiss_path, meta_path = index_paths(small_map, CONF)
    assert faiss_path.is_file() and meta_path.is_file()
    saved = json.loads(meta_path.read_text())
    assert saved["format"] == "wildnav-tile-index" and saved["version"] == 1 and saved["config_hash"] == HASH
    assert {t["id"] for t in saved["tiles"]} == {t.id for t in manifest.tiles}
    index = TileIndex.load(small_map, manifest, CONF, HASH)
    assert index.index.ntotal == meta.total == 20 * 200
    for tid in ("r0000_c0000", "r0002_c0003", "r0003_c0004"):
        ranked = index.rank(_photo_of(small_map, tid), top_k=5)
        assert ranked[0][0] == tid
        assert ranked[0][1] > 3 * ranked[1][1]


def test_ivf_index_on_larger_map(tmp_path):
    folder = make_map(tmp_path / "big", rows=8, cols=10, per_tile=300)  # 24,000 vectors: IVF + SQ4 (the default codec)
    manifest, _, meta = _build(folder)
    assert meta.factory.startswith("IVF") and meta.factory.endswith("SQ4")
    index = TileIndex.load(folder, manifest, CONF, HASH)
    hits = sum(index.rank(_photo_of(folder, t.id, seed=i), top_k=10)[0][0] == t.id
               for i, t in enumerate(manifest.tiles[::7]))
    assert hits == len(manifest.tiles[::7])


def test_lists_on_disk_give_the_in_memory_neighbours(tmp_path):
    import faiss

    from wildnav.index.ondisk import OnDiskLists

    folder = make_map(tmp_path / "big", rows=8, cols=10, per_tile=300)  # 24,000 vectors: IVF + SQ4
    manifest, _, meta = _build(folder)
    on_disk = TileIndex.load(folder, manifest, CONF, HASH, config=IndexConfig(lists_on_disk=True))
    in_memory = TileIndex.load(folder, manifest, CONF, HASH)  # the index's own default: lists in memory
    assert isinstance(on_disk.index, OnDiskLists) and not isinstance(in_memory.index, OnDiskLists)
    assert on_disk.index.ivf.invlists.compute_ntotal() == 0  # the lists left memory
    allowed = [t.id for t in manifest.tiles[:30]]
    for i, t in enumerate(manifest.tiles[::9]):
        photo = _photo_of(folder, t.id, seed=i)
        np.testing.assert_array_equal(on_disk.scores(photo), in_memory.scores(photo))
        np.testing.assert_array_equal(on_disk.scores(photo, allowed), in_memory.scores(photo, allowed))
    # many small shards: the same neighbours and distances as FAISS's own search, row by row
    index = faiss.read_index(str(index_paths(folder, CONF)[0]))
    faiss.extract_index_ivf(index).nprobe = 12
    q = unit(np.random.default_rng(3).normal(size=(200, meta.dim))).astype(np.float32)
    want_d, want_i = index.search(q, 8)
    shards = OnDiskLists(faiss.read_index(str(index_paths(folder, CONF)[0])), shard_bytes=4096)
    shards.ivf.nprobe = 12
    assert len(shards.shards) > 20
    got_d, got_i = shards.search(q, 8)
    np.testing.assert_array_equal(np.sort(got_i, axis=1), np.sort(want_i, axis=1))
    np.testing.assert_allclose(got_d, want_d, rtol=1e-6)
    shards.close()


def test_allowed_tiles_restrict_the_ranking(small_map):
    manifest, _, _ = _build(small_map)
    index = TileIndex.load(small_map, manifest, CONF, HASH)
    allowed = ["r0001_c0001", "r0001_c0002", "r0002_c0001"]
    ranked = index.rank(_photo_of(small_map, "r0001_c0002"), top_k=10, allowed=allowed)
    assert ranked[0][0] == "r0001_c0002"
    assert {t for t, _ in ranked} <= set(allowed)


def test_stale_index_is_refused_and_rebuilt(small_map):
    manifest, loader, _ = _build(small_map)
    with pytest.raises(StaleIndexError, match=r"built for fake \(hash cafe0001.*tilegen index"):
        TileIndex.load(small_map, manifest, CONF, "otherhash")
    # A cache rewritten with other content (same size): caught by its sha256.
    write_cache(small_map, "r0001_c0001", unit(np.random.default_rng(9).normal(size=(200, 32))),
                np.random.default_rng(9))
    with pytest.raises(StaleIndexError, match="r0001_c0001 changed"):
        TileIndex.load(small_map, manifest, CONF, HASH)
    rebuilt = load_or_build(small_map, manifest, CONF, HASH, loader=loader)
    assert rebuilt.rank(_photo_of(small_map, "r0001_c0001"))[0][0] == "r0001_c0001"
    # A tile added to the map since.
    manifest.tiles = manifest.tiles[:-1]
    with pytest.raises(StaleIndexError, match="1 removed"):
        TileIndex.load(small_map, manifest, CONF, HASH)


def test_other_index_version_and_broken_file_are_refused(small_map):
    manifest, _, _ = _build(small_map)
    faiss_path, meta_path = index_paths(small_map, CONF)
    saved = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**saved, "version": 99}))
    with pytest.raises(StaleIndexError, match="version 99"):
        TileIndex.load(small_map, manifest, CONF, HASH)
    meta_path.write_text(json.dumps(saved))
    faiss_path.write_bytes(b"not an index")
    with pytest.raises(StaleIndexError, match="cannot read"):
        TileIndex.load(small_map, manifest, CONF, HASH)
    faiss_path.unlink()
    with pytest.raises(StaleIndexError, match="no fake tile index"):
        TileIndex.load(small_map, manifest, CONF, HASH)


def test_rejoined_index_is_byte_identical_and_sized_exactly():
    """A bundle's index rebuilt from its caches (presized lists) equals FAISS's own add, list for list."""
    import faiss

    from wildnav.index.compact import index_sha256, join_index, split_index

    rng = np.random.default_rng(3)
    x = unit(rng.normal(size=(6000, 32))).astype(np.float32)
    index = faiss.index_factory(32, "IVF40,SQ8")
    index.train(x)
    index.add(x)
    trained, lists_npy = split_index(index)
    lists = np.load(__import__("io").BytesIO(lists_npy))
    chunks = [x[i: i + 700] for i in range(0, len(x), 700)]
    joined = join_index(trained, lists, chunks, batch=1000)  # batches that cut lists across chunks
    assert joined.ntotal == len(x)
    assert index_sha256(joined) == index_sha256(index)
    inv = faiss.downcast_InvertedLists(faiss.extract_index_ivf(joined).invlists)
    assert all(inv.list_size(i) == np.count_nonzero(lists == i) for i in range(40))
    with pytest.raises(StaleIndexError):  # the caches give fewer vectors than the lists name
        join_index(trained, lists, chunks[:-1])
