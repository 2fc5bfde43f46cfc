"""The feature pyramid: a photo whose footprint is large next to the canvas budget matches the coarse level."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.localize.localize_synth import Raster, render_view, truth_lonlat
from tests.localize.test_localize import CAM, angle_diff, grid_convergence, meta_for, pose_at
from wildnav.features.pyramid import map_levels
from wildnav.features.registry import feature_levels
from wildnav.geo import distance_m
from wildnav.localize import PhotoLocalizer, build_localizer
from wildnav.localize.levels import LevelledLocalizer
from wildnav.mapformat import MapFolder

GSD = 0.25
TILE = (1400, 1200)  # production tiles: ALIKED sees them at 800 px, its coarse level at 400 px


@pytest.fixture(scope="module")
def fine_world(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Raster]:
    from wildnav.world import generate_world

    path = generate_world(tmp_path_factory.mktemp("levels") / "world.tif", size_px=(1400, 1200), gsd_m=GSD, seed=5,
                          overviews=False)  # fmt: skip
    return path, Raster.open(path)


@pytest.fixture(scope="module")
def levelled_map(fine_world: tuple[Path, Raster], tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tilegen.build import build_map

    world, raster = fine_world
    out = tmp_path_factory.mktemp("levels") / "map"
    # the levels named (the rule would pick aliked + aliked-native for 40-150 m flights over 0.25 m)
    report = build_map([str(world)], out, gsd=GSD, tile_size=TILE, features="aliked", crs=raster.crs,
                       levels=["aliked-400"])  # fmt: skip
    assert report.complete
    return out


def test_build_writes_the_levels_asked_for_and_records_them(levelled_map: Path) -> None:
    manifest = json.loads((levelled_map / "map.json").read_text())
    assert set(manifest["features"]) == {"aliked", "aliked-400"}
    assert manifest["settings"]["levels"]["names"] == ["aliked", "aliked-400"]
    assert map_levels(MapFolder(levelled_map).load(), "aliked") == ["aliked", "aliked-400"]  # `tilegen features`
    for name in ("aliked", "aliked-400"):
        caches = sorted((levelled_map / "features" / name).glob("*.npz"))
        assert len(caches) == len(manifest["tiles"]) >= 1
    assert feature_levels("aliked", 1400) == ["aliked", "aliked-400"]
    assert feature_levels("aliked", 320) == ["aliked"]  # small tiles: the coarse level would see the same pixels
    assert feature_levels("sift", 1400) == ["sift"]  # scale-invariant: no pyramid


def test_large_footprint_uses_the_coarse_level_and_is_fixed(levelled_map: Path, fine_world, tmp_path: Path) -> None:
    _, raster = fine_world
    # a small canvas budget (40k px instead of 160k) puts a 1-tile world's views where a real fine map's are
    loc, note = build_localizer(levelled_map, "aliked", use_index=False, max_work_pixels=40_000)
    assert isinstance(loc, LevelledLocalizer) and "aliked-400" in note
    # a ~200 m wide footprint on a 0.25 m map, 45 deg from north: a rotated canvas of ~320k px of base-level
    # features, a 2.8x shrink to fit the 40k px budget (MAX_LEVEL_SHRINK 2.5); 1.4x on the coarse level
    high = pose_at(raster, 0.5, 0.5, 150.0, 45.0)
    low = pose_at(raster, 0.5, 0.5, 50.0, 45.0)
    assert loc.level_for((CAM.height, CAM.width), meta_for(high)).extractor.name == "aliked-400"
    assert loc.level_for((CAM.height, CAM.width), meta_for(low)).extractor.name == "aliked"
    assert loc.level_for((CAM.height, CAM.width), meta_for(high, altitude=False)) is None  # footprint unknown
    r = loc.localize(render_view(raster, CAM, high), meta_for(high))
    assert r.is_fix, r
    assert r.extra["level"] == "aliked-400"
    lon, lat = truth_lonlat(raster, high)
    assert distance_m(r.longitude, r.latitude, lon, lat) <= 4 * 0.875  # 4 px of the coarse level's features
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"\xff\xd8 not a jpeg")
    assert loc.localize(bad).status == "no_fix:unreadable_image"  # never raises for a bad photo
    assert loc.localize_file(bad).status == "no_fix:unreadable_image"


def test_the_levelled_localizer_is_a_photo_localizer_without_forwarding(levelled_map: Path) -> None:
    loc, _ = build_localizer(levelled_map, "aliked", use_index=False)
    assert isinstance(loc, LevelledLocalizer) and isinstance(loc, PhotoLocalizer)
    assert "__getattr__" not in vars(LevelledLocalizer)
    base = loc.base
    assert (loc.folder, loc.manifest, loc.tiles, loc.config) == (base.folder, base.manifest, base.tiles, base.config)
    assert loc.extractor.name == "aliked" and loc.decode_long_side == base.decode_long_side
    with pytest.raises(AttributeError):
        _ = loc.verifier  # a level's own stage is not the pyramid's


def test_photo_without_heading_is_fixed_by_the_coarse_level_heading_presearch(levelled_map: Path, fine_world) -> None:
    _, raster = fine_world
    loc, _ = build_localizer(levelled_map, "aliked", use_index=False)
    pose = pose_at(raster, 0.45, 0.55, 60.0, 130.0)  # 130 deg: 5 deg off the nearest rotation of the search
    meta = meta_for(pose, heading=False)
    assert loc.level_for((CAM.height, CAM.width), meta).extractor.name == "aliked"
    r = loc.localize(render_view(raster, CAM, pose), meta)
    assert r.is_fix, r
    assert r.extra["heading_search"].startswith("pre-search on aliked-400: 135")
    assert angle_diff(r.heading_deg, 130.0 + grid_convergence(raster, pose)) < 2.0  # from the homography
    lon, lat = truth_lonlat(raster, pose)
    # 4 px of the base level's features (0.44 m: 1400 px tiles seen at 800 px); 35 inliers on a 1-tile world:
    # int8 caches gave 0.63 m here, int4 1.49 m (real imagery: bench/RESULTS.md "precision int8 -> int4")
    assert distance_m(r.longitude, r.latitude, lon, lat) <= 4 * GSD * TILE[0] / 800


def test_a_bundle_packed_for_a_missions_heights_holds_only_its_levels(levelled_map: Path, fine_world,
                                                                     tmp_path: Path) -> None:
    """``tilegen pack --altitude 50-60``: the coarse level no photo of that mission uses stays home, and `wildnav
    run` on the bundle matches on the levels it holds."""
    import zipfile

    from tilegen.bundle import pack

    _, raster = fine_world
    every = pack(levelled_map, tmp_path / "every.wnav", measure=False, models="none")
    mission = pack(levelled_map, tmp_path / "low.wnav", measure=False, flights=((50.0, 60.0), None), models="none")
    assert set(every.info.extractors) == {"aliked", "aliked-400"} and set(mission.info.extractors) == {"aliked"}
    with zipfile.ZipFile(mission.path) as zf:
        assert not [n for n in zf.namelist() if n.startswith("features/aliked-400/")]
    assert mission.size_bytes < 0.8 * every.size_bytes
    loc, note = build_localizer(mission.path, "aliked", use_index=False)
    assert not isinstance(loc, LevelledLocalizer) and "aliked-400" not in note
    pose = pose_at(raster, 0.5, 0.5, 55.0, 20.0)
    r = loc.localize(render_view(raster, CAM, pose), meta_for(pose))
    assert r.is_fix, r
    lon, lat = truth_lonlat(raster, pose)
    assert distance_m(r.longitude, r.latitude, lon, lat) <= 4 * GSD


def test_the_full_search_reuses_what_a_failed_presearch_computed(levelled_map: Path, fine_world, monkeypatch) -> None:
    from wildnav.localize.work import PhotoWork

    _, raster = fine_world
    loc, _ = build_localizer(levelled_map, "aliked", use_index=False)
    pose = pose_at(raster, 0.45, 0.55, 60.0, 130.0)
    meta = meta_for(pose, heading=False)
    image = render_view(raster, CAM, pose)
    level = loc.level_for(image.shape, meta)
    calls = {"extract": 0, "verify": 0}
    extract, verify = level.extract_view, level.verifier.verify

    def counted(name, fn):
        def call(*a, **kw):
            calls[name] += 1
            return fn(*a, **kw)
        return call

    monkeypatch.setattr(level, "extract_view", counted("extract", extract))
    monkeypatch.setattr(level.verifier, "verify", counted("verify", verify))
    fresh = level.localize(image, meta)  # the full rotation search alone
    alone = dict(calls)
    work = PhotoWork()
    level.localize(image, meta, rotations=[315.0, 135.0], work=work)  # a first pass on two of the rotations
    calls.update(extract=0, verify=0)
    again = level.localize(image, meta, work=work)  # the full search after it
    assert fresh.is_fix and again.status == fresh.status
    assert (again.latitude, again.longitude, again.inliers, again.confidence, again.tile) == (
        fresh.latitude, fresh.longitude, fresh.inliers, fresh.confidence, fresh.tile)  # fmt: skip
    assert again.extra["verified_tiles"] == fresh.extra["verified_tiles"]
    n_views = alone["extract"] // 8  # views per rotation
    assert n_views >= 1 and calls["extract"] == alone["extract"] - 2 * n_views  # 315 and 135 deg extracted once
    assert calls["verify"] < alone["verify"]  # the fix's pair (135 deg) was verified by the first pass alone


def test_photo_without_heading_on_the_coarsest_level_is_presearched_on_its_central_crops(levelled_map: Path,
                                                                                          fine_world) -> None:
    _, raster = fine_world
    # a 60k px canvas budget: the 170 m photo lands on aliked-400, the coarsest level, whose views the pre-search
    # cuts to their central 40k px
    loc, _ = build_localizer(levelled_map, "aliked", use_index=False, max_work_pixels=60_000)
    pose = pose_at(raster, 0.5, 0.5, 170.0, 130.0)
    meta = meta_for(pose, heading=False)
    assert loc.level_for((CAM.height, CAM.width), meta).extractor.name == "aliked-400"
    r = loc.localize(render_view(raster, CAM, pose), meta)
    assert r.is_fix, r
    assert r.extra["heading_search"].startswith("pre-search on aliked-400 (central crops): 135")
    lon, lat = truth_lonlat(raster, pose)
    assert distance_m(r.longitude, r.latitude, lon, lat) <= 4 * 0.875  # 4 px of the coarse level's features
