"""bench/bench_real.py: its degraded map raster keeps the georeferencing, and it skips without real data."""

from __future__ import annotations

import math

import numpy as np
import pytest
import rasterio
from affine import Affine

from bench import bench_real
from wildnav.geo import from_lonlat


def _mosaic(path, w=400, h=300, res=0.3):
    """A textured EPSG:3857 raster near 43.5 N with its left 40 columns masked out."""
    x, y = from_lonlat("EPSG:3857", -80.57, 43.5)
    tr = Affine(res, 0, float(x), 0, -res, float(y))
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (3, h, w), dtype=np.uint8)
    mask = np.full((h, w), 255, np.uint8)
    mask[:, :40] = 0
    with rasterio.open(path, "w", driver="GTiff", width=w, height=h, count=3, dtype="uint8", crs="EPSG:3857",
                       transform=tr) as dst:
        dst.write(img)
        dst.write_mask(mask)
    return tr


def test_degraded_raster_is_coarser_with_the_same_footprint_and_mask(tmp_path, monkeypatch):
    monkeypatch.setattr(bench_real, "OUT", tmp_path / "out")
    src = tmp_path / "area.tif"
    tr = _mosaic(src)
    out = bench_real.degraded_raster(src, gsd_m=0.4)
    assert out.parent == tmp_path / "out" / "degraded" and bench_real.degraded_raster(src, gsd_m=0.4) == out
    with rasterio.open(src) as a, rasterio.open(out) as b:
        assert b.crs == a.crs
        ground = abs(b.transform.a) * math.cos(math.radians(43.5))
        assert ground == pytest.approx(0.4, rel=0.02)
        for u, v in zip(a.bounds, b.bounds, strict=True):
            assert v == pytest.approx(u, abs=1e-6)
        m = b.dataset_mask()
        cols_masked = 40 * tr.a / abs(b.transform.a)
        assert m[:, : int(cols_masked) - 1].max() == 0 and m[:, int(cols_masked) + 2 :].min() == 255
        assert b.read(1).std() < a.read(1).std() * 0.6  # blurred and resampled


def test_main_skips_cleanly_without_real_data(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bench_real, "REAL", tmp_path / "absent")
    assert bench_real.main([]) == 0
    assert "skipped" in capsys.readouterr().out


def test_row_summary_and_table_count_what_they_say(tmp_path):
    def photo(status, err, sigma, nh, t=1.0):
        return {"name": "x", "status": status, "error_m": err, "sigma_m": sigma, "time_s": t, "no_heading": nh}

    row = bench_real.Row("a", "native", "aliked", "m", [
        photo("fix", 3.0, 2.0, False), photo("fix", 30.0, 1.0, False), photo("fix", 80.0, 50.0, True, 5.0),
        photo("no_fix:few_matches", None, None, True, 3.0),
    ])
    s = row.summary()
    assert (s["views"], s["fixes"], s["wrong"]) == (4, 3, 1)
    assert s["within"] == {10: 1, 25: 1, 50: 2} and s["median_err_m"] == 30.0
    assert (s["within_2sigma"], s["sigma_n"]) == (2, 3) and s["misses"] == {"few_matches": 1}
    nh = row.summary(no_heading=True)
    assert (nh["views"], nh["fixes"], nh["s_per_photo"]) == (2, 1, 4.0)
    line = bench_real.format_table([row]).splitlines()[2]
    assert "| 4 | 3 | 75% | 25% | 25% | 50% | 1 | 30.0 | 2/3 (67%) | 2.00 | 2, 1, 0, 4.00 | few_matches 1 |" in line
    bench_real.save_row(tmp_path / "r", tmp_path / "c", row)
    assert bench_real.load_rows(tmp_path / "r", tmp_path / "c")[0].summary() == s
