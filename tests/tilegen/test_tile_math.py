"""Property tests (hypothesis) for the tile math: grid coverage and pixel <-> world round trips, XYZ coverage."""

from __future__ import annotations

import math

import mercantile
import numpy as np
from affine import Affine
from hypothesis import given, settings
from hypothesis import strategies as st

from tilegen.grid import bbox_to_crs, make_grid, step_px, tiles_along
from tilegen.sources import SourceSpec
from tilegen.xyz import output_tile_xyz, tile_url
from wildnav.geo import LngLatBbox, map_to_pixel, pixel_to_map, utm_crs_for

lons = st.floats(-179.0, 178.9)
lats = st.floats(-79.0, 79.0)
sizes_m = st.floats(30.0, 3000.0)
gsds = st.sampled_from([0.05, 0.1, 0.15, 0.3, 0.5, 1.0, 2.5])
tile_sizes = st.tuples(st.integers(32, 1400), st.integers(32, 1200))
overlaps = st.sampled_from([0.0, 0.1, 0.25, 0.5, 0.75])


def _bbox(lon: float, lat: float, w_m: float, h_m: float) -> LngLatBbox:
    dlat = h_m / 111_320.0
    dlon = w_m / (111_320.0 * math.cos(math.radians(lat)))
    return LngLatBbox(lon, lat, lon + dlon, lat + dlat)


@settings(max_examples=30, deadline=None)
@given(lons, lats, sizes_m, sizes_m, gsds, tile_sizes, overlaps)
def test_grid_covers_bbox_with_exact_tiles(lon, lat, w_m, h_m, gsd, size, overlap) -> None:
    bbox = _bbox(lon, lat, w_m, h_m)
    crs = utm_crs_for(*bbox.center)
    bounds = bbox_to_crs(bbox, crs)
    g = make_grid(bounds, crs, gsd, size, overlap)
    # every tile is exactly tile_size px of exactly gsd
    t00 = g.tile_transform(0, 0)
    assert t00.a == gsd and t00.e == -gsd
    last = g.tile_bounds(g.rows - 1, g.cols - 1)
    assert g.origin_x <= bounds[0] + 1e-6 and g.origin_y >= bounds[3] - 1e-6
    assert last[2] >= bounds[2] - 1e-6 and last[1] <= bounds[1] + 1e-6
    # adjacent tiles overlap by the requested fraction (to the pixel)
    sx, sy = step_px(size[0], overlap), step_px(size[1], overlap)
    assert abs(sx - size[0] * (1 - overlap)) <= 0.5 and abs(sy - size[1] * (1 - overlap)) <= 0.5
    if g.cols > 1:
        assert abs(g.tile_transform(0, 1).c - t00.c - sx * gsd) < 1e-6
    # no superfluous tile: dropping the last column/row would leave part of the bbox uncovered
    if g.cols > 1:
        assert g.tile_bounds(0, g.cols - 2)[2] < bounds[2] + 1e-6
    if g.rows > 1:
        assert g.tile_bounds(g.rows - 2, 0)[1] > bounds[1] - 1e-6


@settings(max_examples=50, deadline=None)
@given(st.floats(-1e6, 1e6), st.floats(-1e7, 1e7), gsds, st.floats(-5, 2000), st.floats(-5, 2000))
def test_pixel_world_pixel_round_trip(x0, y0, gsd, px, py) -> None:
    t = Affine(gsd, 0, x0, 0, -gsd, y0)
    x, y = pixel_to_map(t, px, py)
    bx, by = map_to_pixel(t, x, y)
    assert abs(float(bx) - px) < 1e-6 * max(1.0, abs(x0) / gsd) and abs(float(by) - py) < 1e-6 * max(1, abs(y0) / gsd)


@given(st.integers(1, 10_000), st.integers(16, 2000), st.integers(1, 2000))
def test_tiles_along_minimal_cover(extent, size, step) -> None:
    step = min(step, size)
    n = tiles_along(extent, size, step)
    assert (n - 1) * step + size >= extent
    assert n == 1 or (n - 2) * step + size < extent


@settings(max_examples=20, deadline=None)
@given(lons, st.floats(-70, 70), st.floats(50, 800), st.sampled_from([14, 16, 17, 18, 19]))
def test_xyz_tiles_cover_the_output_tile(lon, lat, size_m, zoom) -> None:
    crs = utm_crs_for(lon, lat)
    from wildnav.geo import from_lonlat, to_lonlat

    x, y = from_lonlat(crs, lon, lat)
    gsd = size_m / 256
    t = Affine(gsd, 0, float(x), 0, -gsd, float(y))
    tiles = output_tile_xyz(crs, t, 256, 200, zoom)
    assert tiles and all(z == zoom for _, _, z in tiles)
    xs, ys = {a for a, _, _ in tiles}, {b for _, b, _ in tiles}
    assert len(tiles) == len(xs) * len(ys), "a full rectangle of source tiles"
    # every pixel corner of the output tile falls inside one of them
    pxs, pys = np.meshgrid(np.linspace(0, 256, 9), np.linspace(0, 200, 9))
    mx, my = pixel_to_map(t, pxs.ravel(), pys.ravel())
    plon, plat = to_lonlat(crs, mx, my)
    have = set(tiles)
    for a, b in zip(plon, plat, strict=True):
        tl = mercantile.tile(float(a), float(b), zoom)
        assert (tl.x, tl.y, zoom) in have


def test_tile_url_templates() -> None:
    s = SourceSpec(kind="xyz", text="", url="http://h/{z}/{x}/{y}.png")
    assert tile_url(s, 3, 1, 2) == "http://h/3/1/2.png"
    s = SourceSpec(kind="xyz", text="", url="http://h/{z}/{x}/{-y}.png")
    assert tile_url(s, 3, 1, 2) == "http://h/3/1/5.png"
    s = SourceSpec(kind="xyz", text="", url="http://h/{z}/{x}/{y}.png", tms=True)
    assert tile_url(s, 3, 1, 2) == "http://h/3/1/5.png"
    s = SourceSpec(kind="xyz", text="", url="http://h/tile/{z}/{y}/{x}")
    assert tile_url(s, 3, 1, 2) == "http://h/tile/3/2/1"


def test_env_token_in_url(monkeypatch) -> None:
    import pytest

    from wildnav.errors import InvalidInputError

    s = SourceSpec(kind="xyz", text="", url="http://h/{z}/{x}/{y}.png?key={env:TILEGEN_TEST_KEY}")
    monkeypatch.setenv("TILEGEN_TEST_KEY", "s3cret")
    assert tile_url(s, 3, 1, 2) == "http://h/3/1/2.png?key=s3cret"
    monkeypatch.delenv("TILEGEN_TEST_KEY")
    with pytest.raises(InvalidInputError, match="TILEGEN_TEST_KEY"):
        tile_url(s, 3, 1, 2)
