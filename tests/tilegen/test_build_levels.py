"""The level rule: which feature pyramid levels `tilegen build` writes, from the flights the map is for.

One rule (wildnav.features.pyramid.pick_level) picks a photo's level at flight time and, run over the flights a map is
for, the levels written at build time. Planning only (no feature is extracted here): cheap.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tests.tilegen.tgkit import make_raster
from tilegen.build import build_map, plan_build
from tilegen.cli import app
from wildnav.camera import camera_preset
from wildnav.errors import InvalidInputError
from wildnav.features.pyramid import MIN_WORK_SIDE, levels_for_flights, map_levels, pick_level
from wildnav.mapformat import MapFolder

TILE = (1400, 1200)
runner = CliRunner()


def test_the_rule_picks_levels_from_the_map_gsd_and_the_flights() -> None:
    # 40-150 m with a Mavic 3 (the default): a 40 m photo covers 58 m, 220 px of the base level's 0.26 m
    # features on a 0.15 m map (< MIN_WORK_SIDE): the native level; a 150 m one needs a 2.5x+ shrink turned
    # 45 deg: the coarse level
    assert levels_for_flights("aliked", 0.15, TILE) == ["aliked", "aliked-native", "aliked-400"]
    assert levels_for_flights("aliked", 0.40, TILE) == ["aliked", "aliked-native"]  # coarse map: never 400
    assert levels_for_flights("aliked", 0.10, TILE) == ["aliked", "aliked-400"]  # 40 m: 329 px, base enough
    # flights at 100-150 m over 0.20 m: the base level alone serves them (nothing the map would not use)
    assert levels_for_flights("aliked", 0.20, TILE, (100.0, 150.0)) == ["aliked"]
    assert levels_for_flights("aliked", 0.20, TILE, (40.0, 40.0)) == ["aliked", "aliked-native"]
    assert levels_for_flights("aliked", 0.20, TILE, (220.0, 220.0), "h20t") == ["aliked", "aliked-400"]
    assert levels_for_flights("aliked", 0.15, (400, 300)) == ["aliked"]  # small tiles: every level sees 400 px
    assert levels_for_flights("sift", 0.15, TILE) == ["sift"]  # scale-invariant: no pyramid
    # the threshold itself: base-level working side just below / above MIN_WORK_SIDE
    cam = camera_preset("mavic3")
    feature_gsd = 0.20 * 1400 / 800
    alt = MIN_WORK_SIDE * feature_gsd * cam.fx / cam.width
    assert levels_for_flights("aliked", 0.20, TILE, (alt + 0.5, 150.0)) == ["aliked"]
    assert levels_for_flights("aliked", 0.20, TILE, (alt - 0.5, 150.0)) == ["aliked", "aliked-native"]


def test_pick_level_goes_finer_for_small_and_coarser_for_large_footprints() -> None:
    gsds = [0.15, 0.2625, 0.525]  # native, base, coarse of a 0.15 m map (finest first)
    size = (1024, 768)
    # 40 m, H20T-like 1024 px photo (0.055 m/px): 215 px on the base level, 377 px on the native one
    assert pick_level(0.0552, size, 0.0, gsds, 1) == 0
    assert pick_level(0.0552, size, 0.0, gsds[1:], 0) == 0  # no native level: the base, as before
    assert pick_level(0.166, size, 0.0, gsds, 1) == 1  # 120 m: 650 px, a 1.4x shrink at 0 deg: the base
    assert pick_level(0.166, size, 45.0, gsds, 1) == 1  # 2.0x turned 45 deg: still the base
    assert pick_level(0.30, size, 45.0, gsds, 1) == 2  # 220 m: 3.6x on the base: the coarse level
    assert pick_level(0.01, size, 0.0, gsds, 1) == 0  # tiny footprint: the finest there is


def _raster(tmp_path: Path) -> Path:
    r = make_raster(tmp_path / "ortho.tif", "EPSG:32635", (27.0, 60.4), (700, 600), 0.4, seed=3)
    return r.path


def test_plan_stores_the_flights_and_levels_outside_the_map_hash(tmp_path: Path) -> None:
    src = _raster(tmp_path)
    plan = plan_build([str(src)], tmp_path / "map", gsd=0.4, tile_size=TILE, features="aliked")
    assert plan.levels == ("aliked", "aliked-native")
    assert plan.settings["levels"] == {"altitude_m": [40.0, 150.0], "camera": "mavic3", "base": "aliked",
                                       "names": ["aliked", "aliked-native"]}  # fmt: skip
    assert all(t.levels == plan.levels for t in plan.tasks)
    high = plan_build([str(src)], tmp_path / "map", gsd=0.2, tile_size=TILE, features="aliked",
                      altitude=(100.0, 150.0))  # fmt: skip
    assert high.levels == ("aliked",)
    explicit = plan_build([str(src)], tmp_path / "map", gsd=0.4, tile_size=TILE, features="aliked",
                          levels=["aliked-400"])  # fmt: skip
    assert explicit.levels == ("aliked", "aliked-400")
    other = plan_build([str(src)], tmp_path / "map", gsd=0.4, tile_size=TILE, features="aliked", altitude=(60, 90))
    assert other.settings_hash == plan.settings_hash  # same tiles: a re-run for other flights resumes the map
    with pytest.raises(InvalidInputError, match="not a level of aliked"):
        plan_build([str(src)], tmp_path / "map", gsd=0.4, tile_size=TILE, features="aliked", levels=["disk-400"])
    with pytest.raises(InvalidInputError, match="unknown --camera"):
        plan_build([str(src)], tmp_path / "map", gsd=0.4, features="aliked", camera="gopro")


def test_built_map_records_its_flights_and_a_rerun_for_other_flights_resumes(tmp_path: Path) -> None:
    src = _raster(tmp_path)
    out = tmp_path / "map"
    rep = build_map([str(src)], out, gsd=0.4, tile_size=(400, 300), altitude=(30.0, 60.0), camera="h20t")
    assert rep.complete and rep.tiles_written > 0
    manifest = MapFolder(out).load()
    assert manifest.settings["levels"] == {"altitude_m": [30.0, 60.0], "camera": "h20t"}
    assert map_levels(manifest, "aliked") == ["aliked"]  # 400 px tiles: one level (what `tilegen features` adds)
    again = build_map([str(src)], out, gsd=0.4, tile_size=(400, 300), altitude=(80.0, 120.0))
    assert again.tiles_skipped == rep.tiles_written and again.tiles_written == 0
    assert json.loads((out / "map.json").read_text())["settings"]["levels"]["altitude_m"] == [80.0, 120.0]


def test_cli_dry_run_shows_the_levels_and_bad_flights_are_one_error_line(tmp_path: Path) -> None:
    src = _raster(tmp_path)
    base = ["build", "-s", str(src), "-o", str(tmp_path / "m"), "--gsd", "0.4", "--features", "aliked", "--dry-run"]
    r = runner.invoke(app, [*base, "--altitude", "40-150"])
    assert r.exit_code == 0, r.output
    assert "levels     aliked, aliked-native (flights at 40-150 m, camera mavic3)" in r.output
    r = runner.invoke(app, [*base, "--altitude", "150-40"])
    assert r.exit_code != 0 and "error: --altitude must be LOW-HIGH" in r.output
    assert not (tmp_path / "m").exists()
