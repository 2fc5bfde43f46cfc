"""The synthetic world: georeferenced, deterministic, seamless across generation blocks, looks like land."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio
import rasterio.warp

from wildnav.errors import InvalidInputError
from wildnav.world import generate_world
from wildnav.world.generate import _render_block
from wildnav.world.layout import _plan_layout


def test_world_is_a_tiled_georeferenced_geotiff(tiny_world):
    with rasterio.open(tiny_world) as src:
        assert src.crs.to_epsg() == 3067
        assert src.count == 3 and src.dtypes[0] == "uint8"
        assert src.res == pytest.approx((0.15, 0.15))
        assert src.profile["tiled"] and src.compression is not None
        assert src.overviews(1)  # the simulator reads decimated views from them
        lon, lat = rasterio.warp.transform(src.crs, "EPSG:4326", [(src.bounds.left + src.bounds.right) / 2],
                                           [(src.bounds.top + src.bounds.bottom) / 2])
        assert lon[0] == pytest.approx(22.30, abs=1e-6) and lat[0] == pytest.approx(60.40, abs=1e-6)
        arr = src.read()
    assert 20 < arr.mean() < 200 and arr.std() > 10  # textured, not blank


def test_blocks_are_seamless_and_deterministic():
    layout = _plan_layout(1024, 1024, 0.15, 5)
    whole = _render_block(layout, 0, 0, 1024, 512)
    left = _render_block(layout, 0, 0, 512, 512)
    right = _render_block(layout, 512, 0, 512, 512)
    assert np.array_equal(whole, np.concatenate([left, right], axis=1))
    assert np.array_equal(left, _render_block(_plan_layout(1024, 1024, 0.15, 5), 0, 0, 512, 512))


def test_same_seed_same_pixels_other_seed_other_pixels(tmp_path):
    a = generate_world(tmp_path / "a.tif", size_px=256, seed=1, overviews=False)
    b = generate_world(tmp_path / "b.tif", size_px=256, seed=1, overviews=False)
    c = generate_world(tmp_path / "c.tif", size_px=256, seed=2, overviews=False)
    read = lambda p: rasterio.open(p).read()  # noqa: E731
    assert np.array_equal(read(a), read(b))
    assert not np.array_equal(read(a), read(c))


def test_rejects_bad_arguments(tmp_path):
    with pytest.raises(InvalidInputError):
        generate_world(tmp_path / "x.tif", size_px=10)
    with pytest.raises(InvalidInputError):
        generate_world(tmp_path / "x.tif", size_px=256, crs="EPSG:4326")
    assert not (tmp_path / "x.tif").exists()


def test_a_lake_world_has_its_water_in_the_middle_and_the_default_keeps_the_shoreline(tmp_path):
    from wildnav.world.layout import LABEL_WATER

    shore, lake = _plan_layout(400, 400, 1.0, 3), _plan_layout(400, 400, 1.0, 3, lake_radius_m=120.0)
    assert shore.lake is None and lake.lake == (200.0, 200.0, 120.0)
    c = shore.coarse_label.shape[0] // 2
    assert lake.coarse_label[c, c] == LABEL_WATER
    corners = lake.coarse_label[[0, 0, -1, -1], [0, -1, 0, -1]]
    assert (corners != LABEL_WATER).all()  # 280 m from the centre: land
    assert (shore.coarse_label == LABEL_WATER).any() and shore.coarse_label[c, c] != LABEL_WATER
    p = generate_world(tmp_path / "lake.tif", size_px=256, gsd_m=1.0, seed=3, lake_radius_m=60.0, overviews=False)
    with rasterio.open(p) as src:
        assert src.tags()["LAKE_RADIUS_M"] == "60"
        mid = src.read(window=rasterio.windows.Window(108, 108, 40, 40)).astype(float)
    assert mid.std(axis=(1, 2)).max() < 8 and mid[2].mean() > mid[0].mean()  # smooth, blue-grey water
    d = generate_world(tmp_path / "d.tif", size_px=256, gsd_m=1.0, seed=3, overviews=False)
    assert "LAKE_RADIUS_M" not in rasterio.open(d).tags()
    with pytest.raises(InvalidInputError, match="lake radius"):
        generate_world(tmp_path / "x.tif", size_px=256, gsd_m=1.0, lake_radius_m=200.0)
