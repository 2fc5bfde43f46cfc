"""Georeferencing helpers against pyproj and known values."""

import math

import numpy as np
import pytest
from affine import Affine
from hypothesis import given, settings
from hypothesis import strategies as st

from wildnav.errors import InvalidInputError
from wildnav.geo import (
    LngLatBbox,
    distance_m,
    from_lonlat,
    lonlat_to_pixel,
    map_to_pixel,
    parse_bbox,
    pixel_to_lonlat,
    pixel_to_map,
    to_lonlat,
    utm_crs_for,
    xyz_ground_gsd,
    zoom_for_gsd,
)


def test_parse_bbox_accepts_commas_and_spaces():
    assert parse_bbox("22.1,60.3,22.2,60.4") == LngLatBbox(22.1, 60.3, 22.2, 60.4)
    assert parse_bbox("22.1 60.3 22.2 60.4").center == pytest.approx((22.15, 60.35))


@pytest.mark.parametrize(
    "text", ["1,2,3", "a,b,c,d", "10,60,9,61", "10,61,11,60", "200,0,201,1", "0,-89,1,-88", "nan,0,1,1"]
)
def test_parse_bbox_rejects_bad_input(text):
    with pytest.raises(InvalidInputError):
        parse_bbox(text)


@pytest.mark.parametrize(
    ("lon", "lat", "epsg"),
    [(22.3, 60.4, 32634), (-81.9, 29.7, 32617), (134.0, -25.0, 32753), (5.0, 60.0, 32632), (179.9, 0.1, 32660)],
)
def test_utm_zone(lon, lat, epsg):
    assert utm_crs_for(lon, lat).to_epsg() == epsg


def test_lonlat_round_trip_in_utm():
    crs = utm_crs_for(22.3, 60.4)
    x, y = from_lonlat(crs, 22.3, 60.4)
    lon, lat = to_lonlat(crs, x, y)
    assert (float(lon), float(lat)) == pytest.approx((22.3, 60.4), abs=1e-10)


@settings(max_examples=100, deadline=None)
@given(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4), st.floats(0.01, 5), st.floats(-3, 3))
def test_pixel_map_round_trip(px, py, gsd, rot):
    t = Affine.translation(500000, 6700000) @ Affine.rotation(rot) @ Affine.scale(gsd, -gsd)
    x, y = pixel_to_map(t, px, py)
    bx, by = map_to_pixel(t, x, y)
    assert (float(bx), float(by)) == pytest.approx((px, py), abs=1e-6)


def test_pixel_lonlat_round_trip_sub_millimetre():
    crs = "EPSG:32634"
    t = Affine(0.15, 0, 400000, 0, -0.15, 6700000)
    px, py = np.array([0.0, 700.5, 1400.0]), np.array([0.0, 600.25, 1200.0])
    lon, lat = pixel_to_lonlat(t, crs, px, py)
    bx, by = lonlat_to_pixel(t, crs, lon, lat)
    assert np.allclose(bx, px, atol=1e-5) and np.allclose(by, py, atol=1e-5)


def test_geodesic_distance_of_one_degree_of_latitude():
    assert distance_m(22.0, 60.0, 22.0, 61.0) == pytest.approx(111_420, rel=2e-3)


def test_xyz_gsd_and_zoom_choice_at_60n():
    assert xyz_ground_gsd(19, 60.0) == pytest.approx(0.149, abs=1e-3)
    assert zoom_for_gsd(0.15, 60.0) == 19  # first zoom not coarser than 0.15 m
    assert zoom_for_gsd(0.30, 60.0) == 18
    assert zoom_for_gsd(0.15, 60.0, max_zoom=18) == 18
    z = zoom_for_gsd(0.5, 30.0)
    assert xyz_ground_gsd(z, 30.0) <= 0.5 < xyz_ground_gsd(z - 1, 30.0)
    assert math.isfinite(xyz_ground_gsd(0, 0.0))
    with pytest.raises(InvalidInputError):
        zoom_for_gsd(0.0, 60.0)
