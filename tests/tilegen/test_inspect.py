"""tilegen info / verify / preview / providers, feature caches during build, and the real orthophotos."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import rasterio
from PIL import Image
from typer.testing import CliRunner

from tests.tilegen.tgkit import SHARED_RASTERS, SyntheticRaster
from tilegen.build import build_map
from tilegen.cli import app
from wildnav.mapformat import MapFolder

SMALL = (256, 200)
runner = CliRunner()


@pytest.fixture
def built(tmp_path: Path, utm_raster: SyntheticRaster) -> Path:
    out = tmp_path / "map"
    assert build_map([str(utm_raster.path)], out, tile_size=SMALL).complete
    return out


def test_info(built: Path) -> None:
    r = runner.invoke(app, ["info", str(built)])
    assert r.exit_code == 0, r.output
    assert "EPSG:32635" in r.output and "complete" in r.output and "km²" in r.output
    s = json.loads(runner.invoke(app, ["info", str(built), "--json"]).output)
    assert s["tiles"] == len(MapFolder(built).load().tiles) and s["complete"] and s["gsd_m"] == 1.0
    assert 0.11 < s["area_km2"] < 0.14  # 400 x 300 m


def test_verify_ok_then_reports_every_fault(built: Path) -> None:
    r = runner.invoke(app, ["verify", str(built)])
    assert r.exit_code == 0 and "OK" in r.output
    tiles = sorted((built / "tiles").glob("*.tif"))
    tiles[0].write_bytes(tiles[0].read_bytes()[:-10] + b"0123456789")  # bit rot
    tiles[1].unlink()  # lost
    (built / "tiles" / "r0099_c0099.tif").write_bytes(b"stray")  # orphan
    (built / "tiles" / ".r0000_c0000.x.part.tif").write_bytes(b"")  # interrupted write
    r = runner.invoke(app, ["verify", str(built)])
    assert r.exit_code == 1
    kinds = {line.split()[0] for line in r.stdout.splitlines() if line.strip()}
    assert {"checksum", "missing-file", "orphan", "partial"} <= kinds
    assert r.output.strip().splitlines()[-1].startswith("error: ")
    # a re-run repairs it
    assert build_map([str(_source(built))], built, tile_size=SMALL).tiles_written == 2


def _source(built: Path) -> Path:
    return Path(MapFolder(built).load().sources[0]["files"][0])


def test_verify_not_a_map(tmp_path: Path) -> None:
    r = runner.invoke(app, ["verify", str(tmp_path)])
    assert r.exit_code == 1 and "map.json is missing" in r.output


def test_preview_png(built: Path, tmp_path: Path) -> None:
    r = runner.invoke(app, ["preview", str(built), "--out", str(tmp_path / "p.png"), "--size", "300"])
    assert r.exit_code == 0, r.output
    with Image.open(tmp_path / "p.png") as img:
        assert max(img.size) <= 300 and img.mode == "RGB"
        px = img.convert("RGB").getpixel((img.size[0] // 2, img.size[1] // 2))
        assert px != (40, 40, 40)


def test_providers_listing() -> None:
    r = runner.invoke(app, ["providers"])
    assert r.exit_code == 0 and "osm" in r.output and "REFUSED" in r.output


def test_build_with_feature_caches_and_resume(tmp_path: Path, utm_raster: SyntheticRaster) -> None:
    pytest.importorskip("wildnav.features.cache")
    out = tmp_path / "map"
    rep = build_map([str(utm_raster.path)], out, tile_size=SMALL, features="sift")
    assert rep.complete
    m = MapFolder(out).load()
    assert "sift" in m.features and m.features["sift"]["tiles_cached"] == len(m.tiles)
    assert all(t.keypoints.get("sift", 0) > 0 for t in m.tiles)
    assert all(MapFolder(out).cache_path("sift", t.id).is_file() for t in m.tiles)
    # a tile whose cache is lost is rebuilt (tile and cache), the others are skipped
    MapFolder(out).cache_path("sift", m.tiles[0].id).unlink()
    again = build_map([str(utm_raster.path)], out, tile_size=SMALL, features="sift")
    assert again.tiles_written == 1 and again.tiles_skipped == len(m.tiles) - 1
    assert runner.invoke(app, ["verify", str(out)]).exit_code == 0
    MapFolder(out).cache_path("sift", m.tiles[1].id).write_bytes(b"junk")
    r = runner.invoke(app, ["verify", str(out)])
    assert r.exit_code == 1 and "cache-" in r.output


def test_resumed_build_converts_float16_caches_without_rebuilding(tmp_path: Path, utm_raster: SyntheticRaster,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("wildnav.features.cache")
    import numpy as np

    from wildnav.features.registry import CONFS

    out = tmp_path / "map"
    monkeypatch.setitem(CONFS["sift"], "descriptor_dtype", "float16")  # a map made before int8 caches
    assert build_map([str(utm_raster.path)], out, tile_size=SMALL, features="sift").complete
    monkeypatch.setitem(CONFS["sift"], "descriptor_dtype", "int8")
    again = build_map([str(utm_raster.path)], out, tile_size=SMALL, features="sift")
    m = MapFolder(out).load()
    assert again.complete and again.tiles_written == 0 and again.tiles_skipped == len(m.tiles)
    for t in m.tiles:
        with np.load(MapFolder(out).cache_path("sift", t.id)) as z:
            meta = json.loads(str(z["metadata"]))
            assert z["descriptors"].dtype == np.int8 and meta["converted_from"] == "float16"
    assert m.features["sift"]["conf"]["descriptor_dtype"] == "int8"
    assert runner.invoke(app, ["verify", str(out)]).exit_code == 0


@pytest.mark.shared_data
@pytest.mark.parametrize(
    "name",
    ["5b90f92da0d7280005fab355_4310.tif", "test_tiled.tif", "OSBS_029.tif",
     "2018_SJER_3_252000_4107000_image_477.tif", "australia.tif"],
)  # fmt: skip
def test_real_orthophotos(tmp_path: Path, name: str) -> None:
    src = SHARED_RASTERS / name
    if not src.is_file():
        pytest.skip(f"{src} not present")
    out = tmp_path / "map"
    black_edges = name.startswith("5b90")  # its corners are black fill without a declared nodata
    extra = ["--src-nodata", "0"] if black_edges else []
    r = runner.invoke(app, ["build", "-s", str(src), "-o", str(out), "--tile-size", "640x480", "--overlap", "0.1",
                            *extra])  # fmt: skip
    assert r.exit_code == 0, r.output
    m = MapFolder(out).load()
    if black_edges:
        assert m.grid["empty"] and min(t.valid_fraction for t in m.tiles) < 0.5
    assert m.complete and m.tiles and m.crs.startswith(("EPSG:326", "EPSG:327"))
    with rasterio.open(src) as ds:
        native = min(abs(ds.transform.a), abs(ds.transform.e))
    assert m.gsd_m == pytest.approx(native, rel=0.15)  # native ground resolution (Mercator scale aside)
    assert runner.invoke(app, ["verify", str(out)]).exit_code == 0
