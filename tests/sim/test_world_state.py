"""Worlds in another state (wildnav.world.state, wildnav.simulate.change): seasons, the sun's shadows, change."""

from __future__ import annotations

import csv
import hashlib
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio

from wildnav.errors import InvalidInputError
from wildnav.simulate.change import season_shift, world_in_state
from wildnav.world import generate_world
from wildnav.world.generate import changes_path
from wildnav.world.layout import COARSE, LABEL_FIELD, SUN, _plan_layout
from wildnav.world.state import DEFAULT_SUN_AZIMUTH_DEG, WorldState

SIZE, GSD, SEED = (480, 360), 0.5, 4
BIG = (960, 720)
WILDNAV = [sys.executable, "-c", "from wildnav.cli import main; main()"]


def world(path: Path, state: WorldState | None = None, size: tuple[int, int] = SIZE) -> np.ndarray:
    generate_world(path, size_px=size, gsd_m=GSD, seed=SEED, overviews=False, state=state)
    with rasterio.open(path) as ds:
        return np.moveaxis(ds.read(), 0, -1)


@pytest.fixture(scope="module")
def summer(tmp_path_factory) -> np.ndarray:
    return world(tmp_path_factory.mktemp("w") / "summer.tif")


def test_the_default_state_is_the_world_as_always(summer, tmp_path):
    assert WorldState().sun_vector() is SUN and WorldState().shadow_scale() == 1.0
    assert abs(DEFAULT_SUN_AZIMUTH_DEG - 323.13) < 0.01  # north-west
    again = world(tmp_path / "default.tif", WorldState())
    assert hashlib.sha256(again.tobytes()).digest() == hashlib.sha256(summer.tobytes()).digest()
    with rasterio.open(tmp_path / "default.tif") as ds:
        assert "SEASON" not in ds.tags()
    assert not changes_path(tmp_path / "default.tif").exists()


def test_snow_whitens_the_open_ground(summer, tmp_path):
    winter = world(tmp_path / "winter.tif", WorldState(season="winter"))
    label = _plan_layout(*SIZE, GSD, SEED).coarse_label
    fields = np.kron(label == LABEL_FIELD, np.ones((COARSE, COARSE), bool))[: SIZE[1], : SIZE[0]]
    assert fields.mean() > 0.05

    def bright(img: np.ndarray) -> float:
        return float((img.min(axis=2) > 180)[fields].mean())

    assert bright(summer) < 0.02 and bright(winter) > 0.8
    with rasterio.open(tmp_path / "winter.tif") as ds:
        assert ds.tags()["SEASON"] == "winter"


@pytest.mark.parametrize("season", ["autumn", "spring"])
def test_other_seasons_change_the_colours_not_the_layout(summer, tmp_path, season):
    other = world(tmp_path / f"{season}.tif", WorldState(season=season))
    diff = np.abs(other.astype(int) - summer.astype(int)).mean()
    assert diff > 5.0
    water = _plan_layout(*SIZE, GSD, SEED).coarse_label == 1
    water_px = np.kron(water, np.ones((COARSE, COARSE), bool))[: SIZE[1], : SIZE[0]]
    assert np.abs(other.astype(int) - summer.astype(int))[water_px].mean() < 2.0  # the lake stays


def shadow_side(img: np.ndarray, east: bool) -> float:
    """Mean grey just east (or west) of every building, 1-5 m from its walls (the BIG world)."""
    layout = _plan_layout(*BIG, GSD, SEED)
    grey = img.mean(axis=2)
    vals = []
    for b in layout.buildings:
        x0, x1 = b.polygon[:, 0].min(), b.polygon[:, 0].max()
        y0, y1 = int(b.polygon[:, 1].min()), int(b.polygon[:, 1].max())
        xs = (int(x1 + 2), int(x1 + 10)) if east else (int(x0 - 10), int(x0 - 2))
        if xs[0] < 0 or xs[1] > BIG[0] or y0 < 0 or y1 > BIG[1]:
            continue
        vals.append(grey[y0:y1, xs[0]:xs[1]].mean())
    assert len(vals) >= 3
    return float(np.mean(vals))


def test_shadows_fall_opposite_the_sun(tmp_path):
    sun_east = world(tmp_path / "e.tif", WorldState(sun_elevation_deg=20.0, sun_azimuth_deg=90.0), BIG)
    sun_west = world(tmp_path / "w.tif", WorldState(sun_elevation_deg=20.0, sun_azimuth_deg=270.0), BIG)
    # the sun in the east: the ground west of the buildings is in shadow, and the other way round
    assert shadow_side(sun_east, east=False) < shadow_side(sun_west, east=False) - 5
    assert shadow_side(sun_west, east=True) < shadow_side(sun_east, east=True) - 5
    high = world(tmp_path / "h.tif", WorldState(sun_elevation_deg=80.0, sun_azimuth_deg=90.0), BIG)
    assert shadow_side(high, east=False) > shadow_side(sun_east, east=False) + 8  # a high sun: short shadows


def test_change_edits_the_share_asked_and_says_where(summer, tmp_path):
    changed = world(tmp_path / "c.tif", WorldState(change=0.2))
    with rasterio.open(changes_path(tmp_path / "c.tif")) as ds:
        mask = ds.read(1).astype(bool)
        tags = ds.tags()
        assert ds.transform.a == pytest.approx(GSD * COARSE)
    assert 0.15 <= mask.mean() <= 0.25 and float(tags["CHANGED_SHARE"]) == pytest.approx(mask.mean(), abs=1e-3)
    assert int(tags["FELLED_CELLS"]) > 0 and int(tags["REROUTED_ROADS"]) == 1
    px = np.kron(mask, np.ones((COARSE, COARSE), bool))[: SIZE[1], : SIZE[0]]
    diff = np.abs(changed.astype(int) - summer.astype(int)).mean(axis=2)
    assert diff[px].mean() > 5 * diff[~px].mean() + 1.0  # the pixels changed where the mask says, not elsewhere
    with pytest.raises(InvalidInputError, match="--change"):
        WorldState(change=0.9)


def test_simulate_in_winter_with_change_records_the_state(tmp_path):
    src = tmp_path / "world.tif"
    generate_world(src, size_px=(960, 720), gsd_m=GSD, seed=SEED, overviews=False)
    cmd = [*WILDNAV, "simulate", "--raster", str(src), "--count", "3", "--width", "320",
           "--season", "winter", "--change", "0.2", "--sun-elevation", "20"]  # fmt: skip
    res = subprocess.run([*cmd, "--out", str(tmp_path / "f")], capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr
    rows = list(csv.DictReader((tmp_path / "f" / "truth.csv").open()))
    assert len(rows) == 3 and {r["season"] for r in rows} == {"winter"}
    assert all(0.0 <= float(r["changed_share"]) <= 1.0 for r in rows)
    assert rows[0]["sun_elevation_deg"] == "20" and rows[0]["change"] == "0.2"
    variant = world_in_state(src, WorldState(season="winter", sun_elevation_deg=20.0, change=0.2))
    mtime = variant.stat().st_mtime_ns
    photo = cv2.imread(str(tmp_path / "f" / "DJI_0001.JPG"))
    assert photo.mean() > 120  # snow
    res = subprocess.run([*cmd, "--out", str(tmp_path / "g")], capture_output=True, text=True, timeout=180)
    assert res.returncode == 0 and variant.stat().st_mtime_ns == mtime  # rendered once, then reused
    with pytest.raises(InvalidInputError, match="already a world in another state"):
        world_in_state(variant, WorldState(season="autumn"))


def test_a_plain_raster_gets_a_colour_shift_and_refuses_sun_and_change(tmp_path):
    plain = tmp_path / "plain.tif"
    img = world(tmp_path / "src.tif")
    with rasterio.open(tmp_path / "src.tif") as ds:
        profile = ds.profile
    with rasterio.open(plain, "w", **profile) as dst:  # the same pixels without the world's tags
        dst.write(np.moveaxis(img, -1, 0))
    res = subprocess.run([*WILDNAV, "simulate", "--raster", str(plain), "--out",
                          str(tmp_path / "x"), "--count", "2", "--change", "0.1"],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode != 0
    assert "need a procedural world" in res.stderr and "Traceback" not in res.stderr
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    green = (hsv[..., 0] > 35) & (hsv[..., 0] < 65) & (hsv[..., 1] > 60)
    assert green.mean() > 0.2
    autumn = cv2.cvtColor(season_shift(img, "autumn"), cv2.COLOR_RGB2HSV)
    assert autumn[..., 0][green].mean() < hsv[..., 0][green].mean() - 15  # greens moved towards orange
    assert np.array_equal(season_shift(img, "summer"), img)
