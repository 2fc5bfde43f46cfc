"""Prior-driven search: the disc restricts the tiles ranked; the planner grows it and cold-starts."""

from __future__ import annotations

import pytest

from tests.scale.scalekit import CRS, GSD, ORIGIN, TILE_H, TILE_W, make_map
from wildnav.errors import InvalidInputError
from wildnav.geo import to_lonlat
from wildnav.localize import Prior
from wildnav.prior import SearchPlanner, tiles_in_disc


def _latlon(e: float, n: float) -> tuple[float, float]:
    lon, lat = to_lonlat(CRS, e, n)
    return float(lat), float(lon)


def test_disc_selects_only_intersecting_tiles(tmp_path):
    folder = make_map(tmp_path / "m", rows=10, cols=10, per_tile=4)
    manifest = folder.load()
    tw, th = TILE_W * GSD, TILE_H * GSD  # 100 m x 80 m tiles
    # Centre of tile r0004_c0005, radius smaller than half a tile: that tile only.
    e, n = ORIGIN[0] + 5.5 * tw, ORIGIN[1] - 4.5 * th
    assert tiles_in_disc(manifest, Prior(*_latlon(e, n), 30.0)) == ["r0004_c0005"]
    # At a corner shared by four tiles, 10 m: the four tiles.
    e, n = ORIGIN[0] + 5 * tw, ORIGIN[1] - 4 * th
    assert sorted(tiles_in_disc(manifest, Prior(*_latlon(e, n), 10.0))) == [
        "r0003_c0004", "r0003_c0005", "r0004_c0004", "r0004_c0005"]
    # 150 m around a tile centre: ranks 3x5=15... count them: a 300 m disc spans <= 4 columns, <= 5 rows.
    e, n = ORIGIN[0] + 5.5 * tw, ORIGIN[1] - 4.5 * th
    ids = tiles_in_disc(manifest, Prior(*_latlon(e, n), 150.0))
    assert 9 <= len(ids) <= 20 < len(manifest.tiles)
    # Outside the map, far away: nothing.
    assert tiles_in_disc(manifest, Prior(*_latlon(ORIGIN[0] - 5000, ORIGIN[1]), 500.0)) == []


def test_prior_parse():
    assert Prior.parse("60.40,22.46,500") == Prior(60.40, 22.46, 500.0)
    for bad in ("60,22", "a,b,c", "91,0,10", "60,22,-5"):
        with pytest.raises(InvalidInputError):
            Prior.parse(bad)


def test_planner_grows_radius_and_cold_starts_after_misses():
    prior = Prior(60.0, 25.0, 400.0)
    p = SearchPlanner(max_speed_mps=20.0, min_radius_m=100.0, max_misses=3, prior=prior)
    assert p.region(0.0) == prior
    p.record_fix(60.001, 25.0, t=10.0, sigma_m=5.0)
    assert p.region(12.0) == Prior(60.001, 25.0, 100.0 + 40.0)
    p.record_miss(12.0)
    p.record_miss(14.0)
    assert p.region(16.0).radius_m == pytest.approx(100.0 + 120.0)
    p.record_miss(16.0)
    assert p.region(18.0) is None  # cold start: the whole map
    p.record_fix(60.002, 25.0, t=20.0)
    assert p.region(21.0) == Prior(60.002, 25.0, 120.0)
