"""Geography belongs to the map: a tile answers pixel <-> lat/lon and whether it meets a disc, in its map's CRS."""

from __future__ import annotations

import numpy as np
import pytest
from affine import Affine
from pyproj import Geod, Transformer

from wildnav.errors import MapFormatError
from wildnav.geo import LngLatBbox, pixel_to_map
from wildnav.localize import Prior
from wildnav.mapformat import MapFolder, MapManifest, TileRecord, tile_id
from wildnav.prior import tiles_in_disc

CRS = "EPSG:32635"
GSD = 0.5
W, H = 1400, 1200
GEOD = Geod(ellps="WGS84")


def _grid(rows: int = 3, cols: int = 4) -> MapManifest:
    tiles = []
    for r in range(rows):
        for c in range(cols):
            t = Affine(GSD, 0, 400000 + c * 525, 0, -GSD, 6700000 - r * 450)  # 25 % overlap
            tiles.append(TileRecord(tile_id(r, c), f"tiles/{tile_id(r, c)}.tif", r, c, W, H, tuple(t)[:6],
                                    TileRecord.corners_for(t, CRS, W, H), 1.0, "00" * 32))
    return MapManifest("g", CRS, GSD, W, H, 0.25, LngLatBbox(26.0, 60.0, 26.1, 60.1), tiles=tiles)


def test_tile_pixel_lonlat_is_pyproj_through_the_affine_and_inverts():
    tile = _grid().tiles[5]
    to_ll = Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    px, py = np.array([0.0, 700.3, 1400.0]), np.array([0.0, 611.7, 1200.0])
    x, y = pixel_to_map(tile.affine, px, py)
    lon, lat = tile.pixel_to_lonlat(px, py)
    want_lon, want_lat = to_ll.transform(x, y)
    np.testing.assert_allclose(lon, want_lon, atol=1e-10)
    np.testing.assert_allclose(lat, want_lat, atol=1e-10)
    back_x, back_y = tile.lonlat_to_pixel(lon, lat)
    np.testing.assert_allclose(back_x, px, atol=1e-5)
    np.testing.assert_allclose(back_y, py, atol=1e-5)
    # the stored corners are the same answer
    tl_lat, tl_lon = tile.corners["top_left"]
    assert (float(lon[0]), float(lat[0])) == pytest.approx((tl_lon, tl_lat), abs=1e-10)


def test_contains_and_meets_disc_at_the_edge():
    tile = _grid().tiles[0]
    lon_c, lat_c = tile.pixel_to_lonlat(700.0, 600.0)
    assert tile.contains(float(lon_c), float(lat_c))
    # 10 m east of the east edge (the edge is 350 m east of the centre)
    lon_e, lat_e, _ = GEOD.fwd(float(lon_c), float(lat_c), 90.0, 360.0)
    assert not tile.contains(lon_e, lat_e)
    assert not tile.meets_disc(lat_e, lon_e, 9.0)
    assert tile.meets_disc(lat_e, lon_e, 11.0)


def test_manifest_disc_query_agrees_with_every_tile_and_the_prior_module():
    m = _grid()
    rng = np.random.default_rng(3)
    lon0, lat0 = m.tiles[0].pixel_to_lonlat(0.0, 0.0)
    for _ in range(25):
        lon, lat, _ = GEOD.fwd(float(lon0), float(lat0), rng.uniform(90, 180), rng.uniform(0, 2500))
        radius = float(rng.uniform(5, 400))
        ids = m.tiles_meeting_disc(lat, lon, radius)
        assert ids == [t.id for t in m.tiles if t.meets_disc(lat, lon, radius)]
        assert ids == tiles_in_disc(m, Prior(lat, lon, radius))


def test_tiles_get_the_crs_from_their_manifest_and_it_is_not_stored_per_tile(tmp_path):
    m = _grid(1, 2)
    assert {t.crs for t in m.tiles} == {CRS}
    folder = MapFolder(tmp_path / "m")
    folder.save(m)
    assert "crs" not in folder.load().to_json()["tiles"][0]
    assert folder.load().tiles[1].crs == CRS
    lonely = TileRecord.from_json(m.tiles[0].to_json())
    with pytest.raises(MapFormatError, match="no CRS"):
        lonely.pixel_to_lonlat(0.0, 0.0)
