"""The map-folder contract: manifest round trip, validation, map.csv layout."""

import json
from pathlib import Path

import pytest
from affine import Affine

from wildnav.errors import MapFormatError
from wildnav.geo import LngLatBbox, to_lonlat
from wildnav.mapformat import (
    CSV_COLUMNS,
    MapFolder,
    MapManifest,
    TileRecord,
    load_map,
    open_map,
    settings_hash,
    tile_id,
)


def _manifest() -> MapManifest:
    crs = "EPSG:32634"
    t = Affine(0.15, 0, 400000, 0, -0.15, 6700000)
    tile = TileRecord(
        id=tile_id(0, 1),
        file="tiles/r0000_c0001.tif",
        row=0,
        col=1,
        width=1400,
        height=1200,
        transform=tuple(t)[:6],
        corners=TileRecord.corners_for(t, crs, 1400, 1200),
        valid_fraction=0.9,
        sha256="ab" * 32,
    )
    settings = {"gsd": 0.15, "tile_size": [1400, 1200]}
    return MapManifest(
        name="demo",
        crs=crs,
        gsd_m=0.15,
        tile_width=1400,
        tile_height=1200,
        overlap=0.25,
        bbox=LngLatBbox(22.0, 60.0, 22.1, 60.1),
        settings=settings,
        settings_hash=settings_hash(settings),
        tiles=[tile],
    )


def test_manifest_round_trip(tmp_path):
    folder = MapFolder(tmp_path / "m")
    m = _manifest()
    folder.save(m)
    again = folder.load()
    assert again == m
    assert again.tile("r0000_c0001").bounds() == pytest.approx((400000, 6700000 - 180, 400210, 6700000))


def test_corners_come_from_pyproj():
    m = _manifest()
    t = m.tiles[0]
    lon, lat = to_lonlat(m.crs, 400210.0, 6700000 - 180.0)
    assert t.corners["bottom_right"] == pytest.approx((float(lat), float(lon)), abs=1e-12)


def test_map_csv_has_original_wildnav_columns(tmp_path):
    folder = MapFolder(tmp_path)
    folder.save(_manifest())
    lines = (tmp_path / "map.csv").read_text().splitlines()
    assert lines[0].split(",") == list(CSV_COLUMNS)
    name, tl_lat, tl_lon, br_lat, br_lon = lines[1].split(",")
    assert name == "r0000_c0001.tif" and float(tl_lat) > float(br_lat) and float(tl_lon) < float(br_lon)


def test_settings_hash_is_order_independent():
    assert settings_hash({"a": 1, "b": [1, 2]}) == settings_hash({"b": [1, 2], "a": 1})
    assert settings_hash({"a": 1}) != settings_hash({"a": 2})


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.update(format="other"), "not a wildnav map"),
        (lambda d: d.update(format_version=99), "version 99"),
        (lambda d: d.pop("gsd_m"), "malformed"),
        (lambda d: d["tiles"][0].pop("sha256"), "malformed tile"),
    ],
)
def test_bad_manifests_are_refused(tmp_path, mutate, message):
    folder = MapFolder(tmp_path)
    data = _manifest().to_json()
    mutate(data)
    folder.manifest_path.write_text(json.dumps(data))
    with pytest.raises(MapFormatError, match=message):
        load_map(tmp_path)


def test_missing_folder_and_manifest_are_clear_errors(tmp_path):
    with pytest.raises(MapFormatError, match="does not exist"):
        load_map(tmp_path / "nope")
    with pytest.raises(MapFormatError, match=r"map\.json is missing"):
        load_map(tmp_path)
    (tmp_path / "map.json").write_text("{not json")
    with pytest.raises(MapFormatError, match="cannot read"):
        load_map(tmp_path)


@pytest.mark.parametrize(
    ("content", "name", "found"),
    [
        (b"not a zip at all", "x.wnav", "not a ZIP archive"),
        (b"PK\x03\x04" + b"\0" * 26 + b"other.txt", "x.wnav", "a ZIP archive without bundle.json first"),
        (b"\xff\xd8\xff\xe0 a JPEG", "photo.jpg", "not a ZIP archive (tilegen pack makes a .wnav bundle file)"),
    ],
)
def test_a_file_that_is_not_a_bundle_is_named_for_what_it_is(tmp_path, content, name, found):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(MapFormatError) as exc:
        open_map(path)
    assert str(exc.value) == f"{path} is a file but not a wildnav flight bundle: {found}"
    assert "does not exist" not in str(exc.value)


def test_cli_names_a_corrupt_bundle_in_one_error_line(tmp_path):
    import subprocess
    import sys

    bad = tmp_path / "field.wnav"
    bad.write_bytes(b"\0" * 4096)
    photo = tmp_path / "p.jpg"
    photo.write_bytes(b"\xff\xd8\xff")
    wildnav = str(Path(sys.executable).with_name("wildnav"))
    res = subprocess.run([wildnav, "run", "--map", str(bad), "--photos", str(photo), "--out", str(tmp_path / "r.csv")],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode != 0
    errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert errors == [f"error: {bad} is a file but not a wildnav flight bundle: not a ZIP archive"], res.stderr
