"""tilegen pack / unpack / verify: determinism, round trip, budget, corruption and truncation."""

from __future__ import annotations

import hashlib
import json
import shutil
import zipfile
from pathlib import Path

import pytest

from tests.bundle.bundlekit import flip_byte, tilegen
from tilegen.verify import verify_bundle
from wildnav.errors import BundleError
from wildnav.mapformat import BUNDLE_MANIFEST, FIXED_MTIME_NS, SUMS_NAME, BundleFolder


def _pack(map_dir: Path, out: Path, *extra: str) -> Path:
    res = tilegen("pack", map_dir, "--out", out, "--extractor", "sift", "--no-load-check", *extra)
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="module")
def bundle(built_map: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _pack(built_map, tmp_path_factory.mktemp("bundles") / "field.wnav")


def _loaded_index_bytes(map_path: Path) -> bytes:
    """The tile index ``wildnav run`` loads from ``map_path`` (a folder or a bundle), serialized."""
    import faiss

    from wildnav.features import get_extractor
    from wildnav.index import TileIndex
    from wildnav.mapformat import open_map

    folder = open_map(map_path)
    index = TileIndex.load(folder, folder.load(), "sift", get_extractor("sift").config_hash)
    return faiss.serialize_index(index.index).tobytes()


def test_pack_is_deterministic(built_map: Path, bundle: Path, tmp_path: Path) -> None:
    again = _pack(built_map, tmp_path / "again.wnav")
    assert again.read_bytes() == bundle.read_bytes()
    copy = tmp_path / "copy"  # same content, new mtimes everywhere: still the same bytes
    shutil.copytree(built_map, copy, copy_function=shutil.copyfile)
    assert _pack(copy, tmp_path / "copy.wnav").read_bytes() == bundle.read_bytes()


def test_bundle_layout_and_manifest(built_map: Path, bundle: Path) -> None:
    with zipfile.ZipFile(bundle) as zf:
        infos = zf.infolist()
        names = [i.filename for i in infos]
        sums = dict(ln.split("  ")[::-1] for ln in zf.read(SUMS_NAME).decode().splitlines())
        info = json.loads(zf.read(BUNDLE_MANIFEST))
        assert zf.read("map.json") == (built_map / "map.json").read_bytes()
    assert names[:2] == [BUNDLE_MANIFEST, SUMS_NAME] and names[2:] == sorted(names[2:])
    assert {i.date_time for i in infos} == {(2000, 1, 1, 0, 0, 0)}
    assert not any(n.startswith("tiles/") for n in names)  # --tiles none: no imagery
    manifest = json.loads((built_map / "map.json").read_text())
    caches = [n for n in names if n.endswith(".npz")]
    assert len(caches) == len(manifest["tiles"]) == info["tile_count"]
    assert set(sums) == set(names) - {SUMS_NAME} and info["members"] == len(sums)
    assert info["tiles"] == "none" and info["extractors"]["sift"]["index"] is True
    # the index travels without its codes (re-encoded from the caches at load), with the sha256 they give
    assert info["extractors"]["sift"]["index_codes"] == "caches"
    assert {"features/sift/index.trained.faiss", "features/sift/index.lists.npy"} <= set(names)
    assert "features/sift/index.faiss" not in names
    assert info["extractors"]["sift"]["index_sha256"] == hashlib.sha256(
        (built_map / "features/sift/index.faiss").read_bytes()).hexdigest()
    assert all(zf_i.compress_type == zipfile.ZIP_STORED for zf_i in infos if zf_i.filename.endswith(".npz"))


def test_round_trip_pack_unpack_verify(built_map: Path, bundle: Path, tmp_path: Path) -> None:
    res = tilegen("verify", bundle)
    assert res.exit_code == 0, res.output
    out = tmp_path / "drone" / "field"
    res = tilegen("unpack", bundle, "--out", out)
    assert res.exit_code == 0, res.output
    res = tilegen("verify", out)
    assert res.exit_code == 0 and "OK" in res.output, res.output
    for rel in ["map.json", "features/sift/r0000_c0000.npz"]:
        assert (out / rel).read_bytes() == (built_map / rel).read_bytes()
        assert (out / rel).stat().st_mtime_ns == FIXED_MTIME_NS
    assert _loaded_index_bytes(out) == _loaded_index_bytes(built_map)  # index.faiss read as it is
    assert not (out / "tiles").exists()
    res = tilegen("unpack", bundle, "--out", out)  # never over an existing folder
    assert res.exit_code == 1 and "already exists" in res.output
    (out / "features" / "sift" / "r0001_c0001.npz").write_bytes(b"x")  # unpacked copy damaged later
    res = tilegen("verify", out)
    assert res.exit_code == 1 and "features/sift/r0001_c0001.npz" in res.output


@pytest.mark.parametrize("member", ["map.json", "features/sift/r0001_c0002.npz", "features/sift/index.trained.faiss",
                                    "features/sift/index.lists.npy", SUMS_NAME, BUNDLE_MANIFEST])
def test_flipped_byte_is_refused_naming_the_member(bundle: Path, tmp_path: Path, member: str) -> None:
    bad = tmp_path / "bad.wnav"
    shutil.copyfile(bundle, bad)
    flip_byte(bad, member)
    res = tilegen("verify", bad)
    assert res.exit_code == 1 and member in res.output, res.output
    res = tilegen("unpack", bad, "--out", tmp_path / "out")
    assert res.exit_code == 1 and member in res.output, res.output
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out.*"))


def test_corrupted_member_refused_at_read_time(bundle: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.wnav"
    shutil.copyfile(bundle, bad)
    flip_byte(bad, "features/sift/r0002_c0001.npz", at=0.9)
    with BundleFolder(bad) as b:
        b.load()  # the other members are fine
        with pytest.raises(BundleError, match=r"r0002_c0001\.npz") as err:
            b.read_bytes(b.root / "features/sift/r0002_c0001.npz")
    assert err.value.member == "features/sift/r0002_c0001.npz"


@pytest.mark.parametrize("keep", [0.5, 0.999])
def test_truncated_bundle_is_refused_naming_the_member(bundle: Path, tmp_path: Path, keep: float) -> None:
    cut = tmp_path / "cut.wnav"
    data = bundle.read_bytes()
    cut.write_bytes(data[: int(len(data) * keep)])
    info, problems = verify_bundle(cut)
    assert info is None and problems and problems[0].kind == "truncated"
    res = tilegen("verify", cut)
    assert res.exit_code == 1 and ("truncated" in res.output or "cut off" in res.output), res.output
    res = tilegen("unpack", cut, "--out", tmp_path / "out")
    assert res.exit_code == 1 and not (tmp_path / "out").exists()
    if keep == 0.5:  # the member the cut falls in is named
        assert problems[0].member.startswith("features/sift/") and problems[0].member in res.output


def test_max_size_refused_before_writing(built_map: Path, tmp_path: Path) -> None:
    out = tmp_path / "big.wnav"
    res = tilegen("pack", built_map, "--out", out, "--extractor", "sift", "--max-size", "100KB")
    assert res.exit_code == 1 and "--max-size" in res.output and res.output.count("error:") == 1
    assert not out.exists() and not list(tmp_path.iterdir())
    res = tilegen("pack", built_map, "--out", out, "--extractor", "sift", "--max-size", "lots")
    assert res.exit_code == 1 and "cannot read 'lots'" in res.output
    res = tilegen("pack", built_map, "--out", out, "--extractor", "sift", "--max-size", "1GB")
    assert res.exit_code == 0, res.output
    assert "per km²" in res.output and "per tile" in res.output and "loads it in" in res.output


def test_preview_and_full_tiles(built_map: Path, tmp_path: Path) -> None:
    from PIL import Image

    pv = _pack(built_map, tmp_path / "pv.wnav", "--tiles", "preview")
    full = _pack(built_map, tmp_path / "full.wnav", "--tiles", "full")
    with zipfile.ZipFile(pv) as zf:
        jpgs = [n for n in zf.namelist() if n.startswith("previews/")]
        with zf.open(jpgs[0]) as fh:
            assert Image.open(fh).size == (320, 240)  # small tiles are kept at their size
    with zipfile.ZipFile(full) as zf:
        assert zf.read("tiles/r0000_c0000.tif") == (built_map / "tiles/r0000_c0000.tif").read_bytes()
    n_tiles = len(json.loads((built_map / "map.json").read_text())["tiles"])
    assert len(jpgs) == n_tiles
    for b in (pv, full):
        assert tilegen("verify", b).exit_code == 0


def test_an_extractor_is_packed_with_its_pyramid_levels(tmp_path: Path) -> None:
    from types import SimpleNamespace

    from tilegen.bundle import resolve_extractors
    from wildnav.errors import InvalidInputError
    from wildnav.mapformat import MapFolder

    for conf in ("aliked", "aliked-400", "sift"):
        (tmp_path / "features" / conf).mkdir(parents=True)
    manifest = SimpleNamespace(features={"aliked": {}, "aliked-400": {}, "sift": {}})
    folder = MapFolder(tmp_path)
    assert resolve_extractors(manifest, folder, None) == ["aliked", "aliked-400"]  # type: ignore[arg-type]
    assert resolve_extractors(manifest, folder, ["sift"]) == ["sift"]  # type: ignore[arg-type]
    # packed for a mission's heights: only the levels its photos are matched on
    # (wildnav.features.pyramid.levels_for_flights)
    for conf in ("aliked-native",):
        (tmp_path / "features" / conf).mkdir(parents=True)
    fine = SimpleNamespace(features={"aliked": {}, "aliked-native": {}, "aliked-400": {}}, gsd_m=0.15,
                           tile_width=1400, tile_height=1200)
    assert resolve_extractors(fine, folder, None) == ["aliked", "aliked-400", "aliked-native"]  # type: ignore[arg-type]
    assert resolve_extractors(fine, folder, None, ((40.0, 150.0), None)) == [  # type: ignore[arg-type]
        "aliked", "aliked-400", "aliked-native"]
    assert resolve_extractors(fine, folder, None, ((120.0, 120.0), None)) == ["aliked"]  # type: ignore[arg-type]
    assert resolve_extractors(fine, folder, None, ((150.0, 220.0), "mavic3")) == [  # type: ignore[arg-type]
        "aliked", "aliked-400"]
    assert resolve_extractors(fine, folder, None, ((40.0, 60.0), None)) == [  # type: ignore[arg-type]
        "aliked", "aliked-native"]
    (tmp_path / "features" / "aliked-native").rmdir()
    (tmp_path / "features" / "aliked-400").rmdir()  # recorded in map.json but absent: refused, not half-packed
    with pytest.raises(InvalidInputError, match="aliked-400"):
        resolve_extractors(manifest, folder, ["aliked"])  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="no disk feature caches"):
        resolve_extractors(manifest, folder, ["disk"])  # type: ignore[arg-type]


def test_an_ivf_index_travels_without_its_codes(map_copy: Path, tmp_path: Path) -> None:
    """An inverted-file index (the kind large maps get) is packed as its trained quantizer and list numbers; the
    bundle and its unpacked copy re-encode the caches into the folder's index, byte for byte."""
    from wildnav.features import get_extractor
    from wildnav.features.cache import read_tile_features
    from wildnav.index import IndexConfig, build_index
    from wildnav.mapformat import open_map

    folder = open_map(map_copy)
    manifest = folder.load()
    ext = get_extractor("sift")
    meta = build_index(folder, manifest, "sift", ext.config_hash, config=IndexConfig(flat_below=64, nlist=8),
                       loader=lambda t: read_tile_features(folder, t, ext))
    assert meta.factory.startswith("IVF8,") and meta.total > 8 * 39
    whole = (map_copy / "features/sift/index.faiss").read_bytes()
    loaded = _loaded_index_bytes(map_copy)
    bundle = _pack(map_copy, tmp_path / "ivf.wnav")
    with zipfile.ZipFile(bundle) as zf:
        lists = zf.read("features/sift/index.lists.npy")
        index_bytes = sum(zf.getinfo(n).file_size for n in zf.namelist() if "/index." in n)
    assert len(lists) < 2.5 * meta.total + 200  # two bytes per vector, where the codes take 128 + 8
    assert index_bytes < len(whole) / 10
    assert _loaded_index_bytes(bundle) == loaded
    assert tilegen("verify", bundle).exit_code == 0
    out = tmp_path / "drone" / "field"
    assert tilegen("unpack", bundle, "--out", out).exit_code == 0
    assert _loaded_index_bytes(out) == loaded
    flip_byte(bundle, "features/sift/index.lists.npy", at=0.99)
    res = tilegen("verify", bundle)
    assert res.exit_code == 1 and "features/sift/index.lists.npy" in res.output, res.output
