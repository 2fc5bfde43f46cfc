"""tilegen build from local rasters in several CRSs: georeferencing, masks, grid, resume, determinism."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rasterio
from pyproj import CRS
from typer.testing import CliRunner

from tests.tilegen.tgkit import SyntheticRaster, make_raster
from tilegen.build import build_map, plan_build
from tilegen.cli import app
from wildnav.errors import InvalidInputError, MapMismatchError, SourceError
from wildnav.geo import LngLatBbox, pixel_to_lonlat, pixel_to_map, to_lonlat, transformer
from wildnav.mapformat import CSV_COLUMNS, MapFolder, sha256_file

SMALL = (256, 200)
runner = CliRunner()


def _cli(*args: str) -> object:
    return runner.invoke(app, list(args))


def _check_tiles_georef(map_dir: Path) -> dict:
    """Every tile's file transform and manifest corners agree with pyproj to < 1 cm."""
    manifest = json.loads((map_dir / "map.json").read_text())
    crs = CRS.from_user_input(manifest["crs"])
    geod_to = transformer("EPSG:4326", crs)
    for t in manifest["tiles"]:
        with rasterio.open(map_dir / t["file"]) as ds:
            assert ds.crs.to_epsg() == crs.to_epsg()
            assert (ds.width, ds.height) == (t["width"], t["height"]) == tuple(manifest["tile_size_px"])
            assert tuple(ds.transform)[:6] == pytest.approx(t["transform"], abs=1e-9)
            assert ds.transform.a == pytest.approx(manifest["gsd_m"]) and ds.transform.e == pytest.approx(
                -manifest["gsd_m"]
            )
            # corners: manifest lat/lon -> map CRS must land on the pixel-extent corners
            px = {"top_left": (0, 0), "top_right": (ds.width, 0), "bottom_right": (ds.width, ds.height),
                  "bottom_left": (0, ds.height)}  # fmt: skip
            for name, (lat, lon) in t["corners"].items():
                x, y = geod_to.transform(lon, lat)
                ex, ey = pixel_to_map(ds.transform, *px[name])
                assert abs(x - ex) < 0.01 and abs(y - ey) < 0.01, (t["id"], name)
            mask = ds.dataset_mask() > 0
            assert t["valid_fraction"] == pytest.approx(mask.mean(), abs=1e-6)
            assert mask.any()
            rgb = ds.read()
            assert not rgb[:, ~mask].any(), "RGB under the mask must be 0"
        assert sha256_file(map_dir / t["file"]) == t["sha256"]
    return manifest


def _find_marker(map_dir: Path, manifest: dict) -> list[tuple[str, float, float]]:
    """(tile id, lon, lat) of the marker centroid in every tile that holds it whole."""
    found = []
    for t in manifest["tiles"]:
        with rasterio.open(map_dir / t["file"]) as ds:
            rgb = ds.read().astype(int)
            hit = (rgb[0] > 200) & (rgb[1] < 80) & (rgb[2] > 200)
            if hit.sum() < 16:
                continue
            ys, xs = np.nonzero(hit)
            if xs.min() == 0 or ys.min() == 0 or xs.max() == ds.width - 1 or ys.max() == ds.height - 1:
                continue
            lon, lat = pixel_to_lonlat(ds.transform, ds.crs, xs.mean() + 0.5, ys.mean() + 0.5)
            found.append((t["id"], float(lon), float(lat)))
    return found


@pytest.mark.parametrize(
    ("crs", "centre", "res", "alpha"),
    [
        ("EPSG:3857", (24.94, 60.17), 2.0, False),  # Web Mercator at 60 N (1 m on the ground)
        ("EPSG:32635", (27.0, 60.4), 1.0, False),  # UTM at 60 N
        ("EPSG:4326", (24.94, 60.17), (2e-5, 1e-5), False),  # lon/lat degrees
        ("EPSG:32753", (133.9, -23.7), 1.0, True),  # southern-hemisphere UTM, RGBA
    ],
)
def test_build_from_raster_any_crs(tmp_path: Path, crs: str, centre: tuple, res: object, alpha: bool) -> None:
    src = make_raster(tmp_path / "src.tif", crs, centre, (300, 240), res, nodata_block=True, alpha=alpha)  # type: ignore[arg-type]
    out = tmp_path / "map"
    r = _cli("build", "--source", str(src.path), "--out", str(out), "--tile-size", "256x200", "--gsd", "1.0")
    assert r.exit_code == 0, r.output
    manifest = _check_tiles_georef(out)
    assert manifest["complete"] and manifest["missing"] == []
    lat_c = centre[1]
    expect_zone = CRS.from_user_input(manifest["crs"]).utm_zone
    assert expect_zone is not None and expect_zone.endswith("S" if lat_c < 0 else "N")
    # the marker lands where the source says it is (bilinear: within ~1 px of 1 m)
    mlon, mlat = pixel_to_lonlat(src.transform, src.crs, *src.marker_px)
    hits = _find_marker(out, manifest)
    assert hits, "marker not found in any tile"
    for _, lon, lat in hits:
        x0, y0 = transformer("EPSG:4326", manifest["crs"]).transform(float(mlon), float(mlat))
        x1, y1 = transformer("EPSG:4326", manifest["crs"]).transform(lon, lat)
        assert np.hypot(x1 - x0, y1 - y0) < 1.0
    # some tile has nodata, and it is masked (checked above), never black-and-valid
    assert min(t["valid_fraction"] for t in manifest["tiles"]) < 1.0
    csv_lines = (out / "map.csv").read_text().splitlines()
    assert csv_lines[0].split(",") == list(CSV_COLUMNS)
    assert len(csv_lines) == 1 + len(manifest["tiles"])
    assert "Imagery sources" in (out / "ATTRIBUTION.txt").read_text()


def test_grid_overlap_and_snapping(tmp_path: Path, utm_raster: SyntheticRaster) -> None:
    out = tmp_path / "map"
    report = build_map([str(utm_raster.path)], out, tile_size=SMALL, overlap=0.25)
    assert report.complete
    m = MapFolder(out).load()
    assert m.gsd_m == 1.0  # native resolution
    # same CRS and GSD: the grid sits on the source pixel grid (origin = raster origin, no resampling)
    assert m.grid["origin"] == [utm_raster.transform.c, utm_raster.transform.f]
    by_id = {t.id: t for t in m.tiles}
    a, b, c = by_id["r0000_c0000"], by_id["r0000_c0001"], by_id["r0001_c0000"]
    assert b.transform[2] - a.transform[2] == pytest.approx(SMALL[0] * 0.75 * 1.0)
    assert a.transform[5] - c.transform[5] == pytest.approx(SMALL[1] * 0.75 * 1.0)
    # pixel values copied exactly where CRS and GSD match (no resampling blur)
    with rasterio.open(utm_raster.path) as src, rasterio.open(out / a.file) as tile:
        assert np.array_equal(src.read(window=((0, 50), (0, 50))), tile.read(window=((0, 50), (0, 50))))
    # the whole raster is covered
    left = min(t.bounds()[0] for t in m.tiles)
    right = max(t.bounds()[2] for t in m.tiles)
    bottom = min(t.bounds()[1] for t in m.tiles)
    assert left <= utm_raster.transform.c and right >= utm_raster.transform.c + utm_raster.width
    assert bottom <= utm_raster.transform.f - utm_raster.height


def test_rerun_skips_and_is_deterministic(tmp_path: Path, utm_raster: SyntheticRaster) -> None:
    out1, out2 = tmp_path / "a", tmp_path / "b"
    r1 = build_map([str(utm_raster.path)], out1, tile_size=SMALL)
    r2 = build_map([str(utm_raster.path)], out2, tile_size=SMALL)
    h1 = {p.name: sha256_file(p) for p in (out1 / "tiles").glob("*.tif")}
    h2 = {p.name: sha256_file(p) for p in (out2 / "tiles").glob("*.tif")}
    assert h1 == h2 and len(h1) == r1.tiles_written == r2.tiles_written
    again = build_map([str(utm_raster.path)], out1, tile_size=SMALL, resume=True)
    assert again.tiles_written == 0 and again.tiles_skipped == r1.tiles_written and again.complete
    # a damaged tile is detected by checksum and rebuilt identically
    victim = sorted((out1 / "tiles").glob("*.tif"))[0]
    victim.write_bytes(b"garbage")
    fixed = build_map([str(utm_raster.path)], out1, tile_size=SMALL)
    assert fixed.tiles_written == 1 and sha256_file(victim) == h1[victim.name]


def test_empty_tiles_not_written(tmp_path: Path) -> None:
    # two rasters far apart inside one bbox: the cells between them hold no data
    a = make_raster(tmp_path / "a.tif", "EPSG:32635", (27.0, 60.4), (200, 200), 1.0)
    make_raster(tmp_path / "b.tif", "EPSG:32635", (27.012, 60.4), (200, 200), 1.0, seed=1)
    out = tmp_path / "map"
    report = build_map([str(tmp_path / "*.tif")], out, tile_size=SMALL, overlap=0.0)
    assert report.complete
    m = MapFolder(out).load()
    assert len(m.tiles) < m.grid["rows"] * m.grid["cols"]
    assert m.grid["empty"]
    assert not any((out / "tiles" / f"{e}.tif").exists() for e in m.grid["empty"])
    assert a.path.exists()


def test_mosaic_earlier_source_wins(tmp_path: Path) -> None:
    first = make_raster(tmp_path / "1.tif", "EPSG:32635", (27.0, 60.4), (200, 200), 1.0, nodata_block=True)
    second = make_raster(tmp_path / "2.tif", "EPSG:32635", (27.0, 60.4), (200, 200), 1.0, seed=5)
    out = tmp_path / "map"
    build_map([str(first.path), str(second.path)], out, tile_size=(200, 200), overlap=0.0)
    m = MapFolder(out).load()
    assert [t.valid_fraction for t in m.tiles] == [1.0]  # the second one filled the first one's hole
    with rasterio.open(out / m.tiles[0].file) as t, rasterio.open(first.path) as f1, rasterio.open(second.path) as f2:
        got, a, b = t.read(), f1.read(), f2.read()
        assert np.array_equal(got[:, 150:, :], a[:, 150:, :])
        assert np.array_equal(got[:, :50, 150:], b[:, :50, 150:])


def test_settings_mismatch_refused_then_overwrite(tmp_path: Path, utm_raster: SyntheticRaster) -> None:
    out = tmp_path / "map"
    build_map([str(utm_raster.path)], out, tile_size=SMALL)
    with pytest.raises(MapMismatchError, match="different settings"):
        build_map([str(utm_raster.path)], out, tile_size=(300, 300))
    r = _cli("build", "-s", str(utm_raster.path), "-o", str(out), "--tile-size", "300x300")
    assert r.exit_code == 1 and r.output.strip().splitlines()[-1].startswith("error: ")
    report = build_map([str(utm_raster.path)], out, tile_size=(300, 300), overwrite=True)
    assert report.complete and MapFolder(out).load().tile_width == 300
    assert all(p.name.startswith("r") for p in (out / "tiles").iterdir())


def test_explicit_crs_and_gsd(tmp_path: Path, utm_raster: SyntheticRaster) -> None:
    out = tmp_path / "map"
    report = build_map([str(utm_raster.path)], out, tile_size=SMALL, gsd=2.0, crs="EPSG:3067")
    assert report.complete
    m = _check_tiles_georef(out)
    assert m["crs"] == "EPSG:3067" and m["gsd_m"] == 2.0 and m["settings"]["resampling"] == "bilinear"


def test_plan_is_picklable_and_lazy(tmp_path: Path, utm_raster: SyntheticRaster) -> None:
    import pickle

    plan = plan_build([str(utm_raster.path)], tmp_path / "map", tile_size=SMALL)
    assert plan.tasks and not (tmp_path / "map").exists()
    again = pickle.loads(pickle.dumps(plan.tasks[0]))
    assert again == plan.tasks[0]


def test_workers_pool_matches_serial(tmp_path: Path, utm_raster: SyntheticRaster) -> None:
    a = build_map([str(utm_raster.path)], tmp_path / "a", tile_size=SMALL)
    b = build_map([str(utm_raster.path)], tmp_path / "b", tile_size=SMALL, workers=2)
    assert a.tiles_written == b.tiles_written and b.complete
    ha = {p.name: sha256_file(p) for p in (tmp_path / "a" / "tiles").glob("*.tif")}
    hb = {p.name: sha256_file(p) for p in (tmp_path / "b" / "tiles").glob("*.tif")}
    assert ha == hb


# ----------------------------------------------------------------------------------------------- bad input
def _one_line_error(r: object) -> str:
    assert r.exit_code == 1, r.output  # type: ignore[attr-defined]
    lines = [ln for ln in r.output.splitlines() if ln.strip()]  # type: ignore[attr-defined]
    assert lines[-1].startswith("error: "), r.output  # type: ignore[attr-defined]
    assert "Traceback" not in r.output  # type: ignore[attr-defined]
    return lines[-1]


@pytest.mark.parametrize(
    ("bbox", "msg"),
    [("1,2,3", "4 numbers"), ("27.1,60,27.0,61", "inverted"), ("a,b,c,d", "4 numbers"), ("27,95,28,96", "latitudes")],
)
def test_bad_bbox(tmp_path: Path, utm_raster: SyntheticRaster, bbox: str, msg: str) -> None:
    line = _one_line_error(_cli("build", "-s", str(utm_raster.path), "-o", str(tmp_path / "m"), "--bbox", bbox))
    assert msg in line


def test_bbox_outside_sources(tmp_path: Path, utm_raster: SyntheticRaster) -> None:
    line = _one_line_error(_cli("build", "-s", str(utm_raster.path), "-o", str(tmp_path / "m"), "--bbox",
                                "10,10,10.01,10.01"))  # fmt: skip
    assert "outside every source" in line
    assert not (tmp_path / "m").exists()


def test_raster_without_crs(tmp_path: Path) -> None:
    p = tmp_path / "nocrs.tif"
    with rasterio.open(p, "w", driver="GTiff", width=10, height=10, count=3, dtype="uint8",
                       transform=rasterio.Affine(1, 0, 0, 0, -1, 10)) as dst:  # fmt: skip
        dst.write(np.zeros((3, 10, 10), np.uint8))
    assert "no CRS" in _one_line_error(_cli("build", "-s", str(p), "-o", str(tmp_path / "m")))


def test_unreadable_raster(tmp_path: Path) -> None:
    p = tmp_path / "broken.tif"
    p.write_bytes(b"II*\x00 this is not a tiff")
    assert "cannot read raster" in _one_line_error(_cli("build", "-s", str(p), "-o", str(tmp_path / "m")))


def test_missing_source_and_bad_options(tmp_path: Path, utm_raster: SyntheticRaster) -> None:
    assert "not a file" in _one_line_error(_cli("build", "-s", str(tmp_path / "nope.tif"), "-o", str(tmp_path / "m")))
    assert "tile-size" in _one_line_error(
        _cli("build", "-s", str(utm_raster.path), "-o", str(tmp_path / "m"), "--tile-size", "big")
    )
    assert "overlap" in _one_line_error(
        _cli("build", "-s", str(utm_raster.path), "-o", str(tmp_path / "m"), "--overlap", "1.5")
    )
    assert "projected" in _one_line_error(
        _cli("build", "-s", str(utm_raster.path), "-o", str(tmp_path / "m"), "--crs", "EPSG:4326")
    )
    assert "extractor" in _one_line_error(
        _cli("build", "-s", str(utm_raster.path), "-o", str(tmp_path / "m"), "--features", "nosuch")
    )


def test_disk_full_leaves_no_half_tile(tmp_path: Path, utm_raster: SyntheticRaster, monkeypatch) -> None:
    import errno

    import tilegen.tiffio

    calls = {"n": 0}
    real_open = rasterio.open

    def failing_open(path, mode="r", **kw):  # the 3rd tile write hits a full disk
        if mode == "w":
            calls["n"] += 1
            if calls["n"] == 3:
                raise OSError(errno.ENOSPC, "No space left on device")
        return real_open(path, mode, **kw)

    monkeypatch.setattr(tilegen.tiffio.rasterio, "open", failing_open)
    out = tmp_path / "map"
    with pytest.raises(SourceError, match="disk full"):
        build_map([str(utm_raster.path)], out, tile_size=SMALL)
    m = MapFolder(out).load()
    assert not m.complete and len(m.tiles) == 2 and m.missing
    assert not [p for p in (out / "tiles").iterdir() if p.name.startswith(".")]
    monkeypatch.setattr(tilegen.tiffio.rasterio, "open", real_open)
    assert build_map([str(utm_raster.path)], out, tile_size=SMALL).complete


def test_no_sources_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError):
        plan_build([], tmp_path / "m", bbox=LngLatBbox(27, 60, 27.01, 60.01))


def test_lonlat_helpers_consistent() -> None:
    lon, lat = to_lonlat("EPSG:32635", 500000.0, 6700000.0)
    assert abs(float(lon) - 27.0) < 1e-9 and 60 < float(lat) < 61


def test_grey_16bit_raster_one_stretch_for_all_tiles(tmp_path: Path) -> None:
    src = tmp_path / "grey16.tif"
    data = (np.arange(300 * 200).reshape(1, 200, 300) % 4000).astype(np.uint16)
    data[:, :, 150:] += 20000  # the right half is much brighter: a per-tile stretch would differ
    with rasterio.open(src, "w", driver="GTiff", width=300, height=200, count=1, dtype="uint16", crs="EPSG:32635",
                       transform=rasterio.Affine(1, 0, 500000, 0, -1, 6700000)) as dst:  # fmt: skip
        dst.write(data)
    build_map([str(src)], tmp_path / "map", tile_size=SMALL)
    with rasterio.open(tmp_path / "map/tiles/r0000_c0000.tif") as a, rasterio.open(
        tmp_path / "map/tiles/r0000_c0001.tif"
    ) as b:
        left, right = a.read(), b.read()
    assert (left[0] == left[1]).all() and (left[1] == left[2]).all()  # grey -> R = G = B
    # the overlap (source columns 192..255) has the same values in both tiles
    assert np.array_equal(left[:, :, 192:256], right[:, :, 0:64])
