"""The demo's four steps and the forecast's outputs, on a tiny world (tiny tiles, SIFT, 3 photos)."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import rasterio
from typer.testing import CliRunner

from wildnav.cli import app
from wildnav.forecast import BANDS, POINT_COLUMNS, TILE_COLUMNS, run_forecast


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory):
    from wildnav.cli.demo import run_demo

    out = tmp_path_factory.mktemp("demo")
    rep = run_demo(out, world_size=(768, 640), tile_size=(320, 256), count=3, altitude_m=22.0, width=320,
                   extractor="sift", seed=2, plots=True, progress=False)
    return rep


def test_demo_steps_write_world_map_flight_results(tiny_demo):
    rep = tiny_demo
    assert rep.world.is_file() and (rep.map_dir / "map.json").is_file()
    assert rep.tiles >= 4 and any((rep.map_dir / "features" / "sift").glob("*.npz"))
    assert len(list(rep.flight_dir.glob("DJI_*.JPG"))) == 3 and (rep.flight_dir / "truth.csv").is_file()
    with open(rep.results_csv, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3 and all(r["true_latitude"] for r in rows)
    assert rep.geojson.is_file() and (rep.plots_dir / "track.png").is_file()
    assert set(rep.timings_s) >= {"world", "map", "flight", "localize"}
    assert any(line.startswith("photos: 3") for line in rep.summary_lines)
    fixes = [r for r in rep.results if r.is_fix]
    assert fixes, [r.status for r in rep.results]
    assert all(r.error_m is not None and r.error_m < 10 for r in fixes)


def test_forecast_outputs(tiny_demo, tmp_path):
    out = tmp_path / "forecast.tif"
    rep = run_forecast(tiny_demo.map_dir, out, spacing_m=40, altitude_m=22.0, width=320, photometric="mild",
                       max_points=4, extractor="sift")
    assert rep.evaluated and np.isfinite(rep.seconds_per_point)
    with rasterio.open(out) as src, rasterio.open(next((tiny_demo.map_dir / "tiles").glob("*.tif"))) as tile:
        assert src.crs == tile.crs
        assert src.count == len(BANDS) and src.descriptions == BANDS
        fix = src.read(1)
        assert np.nanmax(fix) <= 1 and np.isfinite(fix).any()
    assert rep.png is not None and rep.png.stat().st_size > 1000
    for path, cols in ((rep.tiles_csv, TILE_COLUMNS), (rep.points_csv, POINT_COLUMNS)):
        with open(path, newline="") as fh:
            assert tuple(next(csv.reader(fh))) == cols


def test_forecast_cli_errors(tmp_path):
    r = CliRunner().invoke(app, ["forecast", "--map", str(tmp_path / "none"), "--out", str(tmp_path / "f.tif")])
    assert r.exit_code == 1 and "error:" in r.output
