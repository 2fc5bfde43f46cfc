"""``tilegen refresh`` (issue 22): a flight's fixed photos become a new dated imagery layer of the map.

Over the session's small SIFT world map: an 8-photo flight at 80 m along a line (25 m, 3 s apart), localized once
by ``wildnav run``; each test refreshes a private copy of the map from it.
"""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.worldkit import MAP_TILE_SIZE, copy_map
from tilegen.cli import app as tilegen_app
from wildnav.cli import app as wildnav_app
from wildnav.errors import MapFormatError
from wildnav.mapformat import LAYERS_DIR, MapFolder, MapManifest, layer_records

runner = CliRunner()
LAYER = "2022-06-15"  # the simulated flight's capture date: the default layer name


@pytest.fixture(scope="module")
def flight(small_world: Path, small_world_map: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(photos folder, results.csv of `wildnav run` on the original map)."""
    from wildnav.geo import GEOD
    from wildnav.simulate import GeoSource, Waypoint, simulate_flight

    out = tmp_path_factory.mktemp("refresh_flight")
    with GeoSource(small_world) as src:
        lon0, lat0 = src.center_lonlat
    wps = []
    for k in range(8):
        lon, lat, _ = GEOD.fwd(lon0, lat0, 90.0, (k - 3.5) * 25.0)
        wps.append(Waypoint(float(lon), float(lat), 90.0))
    simulate_flight(small_world, out / "photos", waypoints=wps, altitude_m=80.0, width=320, seed=1, interval_s=3.0)
    res = runner.invoke(wildnav_app, ["run", "--map", str(small_world_map), "--photos", str(out / "photos"),
                                      "--out", str(out / "results.csv"), "--extractor", "sift", "--no-progress"])
    assert res.exit_code == 0, res.output
    return out / "photos", out / "results.csv"


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _write_rows(path: Path, rows: list[dict[str, str]]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def _originals(root: Path) -> dict[str, str]:
    """sha256 of every file of the map but map.json and the layers."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "map.json" and LAYERS_DIR not in p.relative_to(root).parts}  # fmt: skip


def _refresh(map_dir: Path, photos: Path, results: Path, *extra: str) -> str:
    res = runner.invoke(tilegen_app, ["refresh", str(map_dir), "--photos", str(photos), "--results", str(results),
                                      "--no-progress", *extra])  # fmt: skip
    assert res.exit_code == 0, res.output
    return res.output


def test_refresh_writes_a_layer_and_leaves_the_originals_byte_identical(
    flight: tuple[Path, Path], small_world: Path, small_world_map: Path, tmp_path: Path
) -> None:
    photos, results = flight
    fixes = [r for r in _rows(results) if r["status"] == "fix"]
    assert len(fixes) >= 5 and all(r["homography"] and r["layer"] == "base" for r in fixes)
    m = copy_map(small_world_map, tmp_path / "map")
    before = _originals(m)
    out = _refresh(m, photos, results)
    assert f"layer {LAYER}:" in out
    assert _originals(m) == before  # tiles, caches, index, map.csv: not one byte changed
    manifest = MapFolder(m).load()
    raw = json.loads((m / "map.json").read_text())
    assert raw["format_version"] == 2 and manifest.format_version == 2
    (rec,) = layer_records(manifest)
    assert rec.name == LAYER and rec.tiles and rec.flight["results_sha256"]
    assert set(rec.quality) == set(rec.tiles)
    assert all(0.0 <= q["stale"] <= 0.3 for q in rec.quality.values())  # the same season: little disagrees
    import rasterio

    with rasterio.open(m / LAYERS_DIR / LAYER / "tiles" / f"{rec.tiles[0]}.tif") as ds, \
            rasterio.open(m / "tiles" / f"{rec.tiles[0]}.tif") as orig:  # fmt: skip
        assert ds.transform == orig.transform and ds.crs == orig.crs
        valid = ds.dataset_mask() > 0
        assert 0.0 < valid.mean() < 1.0 and not ds.read(1)[~valid].any()  # a validity mask, nodata black
    assert (m / LAYERS_DIR / LAYER / "features" / "sift").is_dir()
    assert (m / LAYERS_DIR / LAYER / "features" / "sift" / "index.faiss").is_file()  # the map has an index
    info = runner.invoke(tilegen_app, ["info", str(m)])
    assert info.exit_code == 0 and "stale" in info.output and rec.tiles[0] in info.output
    # the same flight again: the layer is there, nothing is rewritten
    assert "0 tile(s) written" in _refresh(m, photos, results)
    verify = runner.invoke(tilegen_app, ["verify", str(m), "--no-caches"])
    assert verify.exit_code == 0, verify.output  # the layer's tiles against its own checksums too
    # re-running the map's build (resume) keeps its layers
    res = runner.invoke(tilegen_app, ["-q", "build", "--source", str(small_world), "--out", str(m), "--tile-size",
                                      MAP_TILE_SIZE, "--features", "sift", "--workers", "1"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert [r.name for r in layer_records(MapFolder(m).load())] == [LAYER] and _originals(m) == before


def test_a_wrong_fix_injected_into_results_is_refused(
    flight: tuple[Path, Path], small_world_map: Path, tmp_path: Path
) -> None:
    """A fix 150 m off, with a homography that agrees with it (a consistent wrong match), never enters the map:
    its neighbours along the flight cannot reach it."""
    photos, results = flight
    rows = _rows(results)
    i = next(k for k in range(2, len(rows)) if rows[k]["status"] == "fix")
    bad = rows[i]
    h = np.array([float(v) for v in bad["homography"].split()]).reshape(3, 3)
    shift = 150.0 / 0.5  # metres -> tile px at the map's 0.5 m/px
    h = np.array([[1, 0, shift], [0, 1, 0], [0, 0, 1.0]]) @ h
    bad["homography"] = " ".join(f"{v:.9g}" for v in h.ravel())
    lon = float(bad["longitude"]) + 150.0 / (111_320.0 * np.cos(np.radians(float(bad["latitude"]))))
    bad["longitude"] = f"{lon:.8f}"
    bad_csv = tmp_path / "results.csv"
    _write_rows(bad_csv, rows)
    m = copy_map(small_world_map, tmp_path / "map")
    _refresh(m, photos, bad_csv)
    (rec,) = layer_records(MapFolder(m).load())
    assert rec.refused[bad["filename"]].startswith("disagrees_with_neighbours")
    assert bad["filename"] not in rec.flight["photos_used"]
    assert all(bad["filename"] not in q["photo_files"] for q in rec.quality.values())
    # a fix whose homography disagrees with its latitude/longitude is refused as well
    rows = _rows(results)
    rows[i]["longitude"] = bad["longitude"]
    _write_rows(bad_csv, rows)
    m2 = copy_map(small_world_map, tmp_path / "map2")
    _refresh(m2, photos, bad_csv)
    (rec2,) = layer_records(MapFolder(m2).load())
    assert rec2.refused[bad["filename"]].startswith("homography_disagrees")


def test_an_interrupted_refresh_resumes(
    flight: tuple[Path, Path], small_world_map: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import tilegen.refresh as refresh

    photos, results = flight
    m = copy_map(small_world_map, tmp_path / "map")
    real = refresh.write_tile_features
    calls = {"n": 0}

    def dies_after_three(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] > 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(refresh, "write_tile_features", dies_after_three)
    with pytest.raises(KeyboardInterrupt):
        refresh.refresh_map(m, [photos], results)
    assert not MapFolder(m).load().layers  # the map names no half-written layer
    partial = MapFolder(m / LAYERS_DIR / LAYER).load()
    assert len(partial.tiles) == 3 and partial.missing and not partial.complete
    monkeypatch.setattr(refresh, "write_tile_features", real)
    report = refresh.refresh_map(m, [photos], results)
    assert len(report.kept) == 3 and report.written
    (rec,) = layer_records(MapFolder(m).load())
    assert sorted(rec.tiles) == sorted(report.kept + report.written)
    assert MapFolder(m / LAYERS_DIR / LAYER).load().complete


def test_a_refreshed_map_localizes_on_its_new_layer_and_the_csv_names_it(
    flight: tuple[Path, Path], small_world_map: Path, tmp_path: Path
) -> None:
    photos, results = flight
    m = copy_map(small_world_map, tmp_path / "map")
    _refresh(m, photos, results)
    out = tmp_path / "again.csv"
    res = runner.invoke(wildnav_app, ["run", "--map", str(m), "--photos", str(photos), "--out", str(out),
                                      "--extractor", "sift", "--no-progress"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert f"layers {LAYER}" in res.output
    rows = _rows(out)
    assert all("@" not in r["tile"] for r in rows) and {r["layer"] for r in rows} <= {"base", LAYER, ""}
    # the layer finds, the original imagery places: a layer tile's fix whose original tile verifies too rests on
    # the original (base_places); without that rule the layer gives the fixes, and the CSV names it
    from wildnav.accuracy import result_sigma_m
    from wildnav.localize import build_localizer

    quality = layer_records(MapFolder(m).load())[0].quality
    on_layer, placed = [], []
    for base_places in (False, True):
        loc, _ = build_localizer(m, "sift", base_places=base_places)
        for p in sorted(photos.glob("*.JPG")):
            r = loc.localize(p)
            if r.is_fix and base_places and r.extra.get("found_on_layer") == LAYER:
                placed.append(r)
                assert r.extra.get("layer") in (None, "base")  # the original tile's fix
            elif r.is_fix and not base_places and r.extra.get("layer") == LAYER:
                on_layer.append(r)
                # a fix on the layer is no better placed than the fixes the layer was made from
                sigma = result_sigma_m(r, loc.manifest.gsd_m)
                assert sigma is not None and sigma >= quality[r.tile]["max_sigma_m"] - 0.01
    assert on_layer  # these photos are the layer's own: the layer matches them better than the original does
    cli_layers = {r["filename"]: r["layer"] for r in rows if r["status"] == "fix"}
    assert all(cli_layers.get(r.filename) == "base" for r in placed)
    # rendering from the map (wildnav forecast, simulate --map) takes the freshest layer's pixels where it has them
    import rasterio

    from wildnav.simulate import GeoSource

    (rec,) = layer_records(MapFolder(m).load())
    with rasterio.open(m / "tiles" / f"{rec.tiles[0]}.tif") as ds:
        base_rgb = ds.read([1, 2, 3])
    with rasterio.open(m / LAYERS_DIR / LAYER / "tiles" / f"{rec.tiles[0]}.tif") as ds:
        layer_rgb, valid = ds.read([1, 2, 3]), ds.dataset_mask() > 0
        r, c = (int(v[len(v) // 2]) for v in np.nonzero(valid & (layer_rgb != base_rgb).any(axis=0)))
        x, y = ds.transform @ (c + 0.5, r + 0.5)
    with GeoSource(m) as src:
        rgb, ok, t = src.read(np.array([x]), np.array([y]), 1.0)
    col, row = (int(v) for v in ~t @ (x, y))
    assert ok[row, col] and (rgb[row, col] == layer_rgb[:, r, c]).all()
    # a flight bundle packed from the refreshed map carries the layer
    bundle = tmp_path / "m.wnav"
    assert runner.invoke(tilegen_app, ["pack", str(m), "--out", str(bundle)]).exit_code == 0
    res = runner.invoke(wildnav_app, ["run", "--map", str(bundle), "--photos", str(photos), "--out",
                                      str(tmp_path / "b.csv"), "--extractor", "sift", "--no-progress"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert f"layers {LAYER}" in res.output

    def same(rs: list[dict[str, str]]) -> list[tuple[str, ...]]:
        return [(r["filename"], r["status"], r["latitude"], r["longitude"], r["layer"]) for r in rs]

    assert same(_rows(tmp_path / "b.csv")) == same(rows)


def test_a_second_flight_is_placed_by_the_original_imagery_where_it_matches_as_well(
    flight: tuple[Path, Path], small_world: Path, small_world_map: Path, tmp_path: Path
) -> None:
    """Flight 2 (another path, same season) over a map refreshed from flight 1: where a layer tile's fix is found,
    the original tile verifies it too and matches at least as well, so the original's registration places it."""
    from wildnav.geo import GEOD
    from wildnav.localize import build_localizer
    from wildnav.simulate import GeoSource, Waypoint, simulate_flight

    photos, results = flight
    m = copy_map(small_world_map, tmp_path / "map")
    _refresh(m, photos, results)
    with GeoSource(small_world) as src:
        lon0, lat0 = src.center_lonlat
    wps = []
    for k in range(5):
        lon, lat, _ = GEOD.fwd(lon0, lat0, 90.0, (k - 2) * 25.0)
        lon, lat, _ = GEOD.fwd(lon, lat, 0.0, 12.0)  # 12 m north of flight 1's line
        wps.append(Waypoint(float(lon), float(lat), 90.0))
    simulate_flight(small_world, tmp_path / "f2", waypoints=wps, altitude_m=80.0, width=320, seed=2, interval_s=3.0)
    truth = {r["filename"]: (float(r["longitude"]), float(r["latitude"])) for r in _rows(tmp_path / "f2" / "truth.csv")}
    out: dict[bool, dict[str, object]] = {}
    for base_places in (False, True):
        loc, _ = build_localizer(m, "sift", base_places=base_places)
        out[base_places] = {p.name: loc.localize(p) for p in sorted((tmp_path / "f2").glob("*.JPG"))}
    placed = [r for r in out[True].values() if r.is_fix and r.extra.get("found_on_layer") == LAYER]
    assert placed
    for r in placed:
        before = out[False][r.filename]
        assert before.is_fix and before.extra.get("layer") == LAYER  # without the rule the layer gave it
        assert r.extra.get("layer") in (None, "base")
        lon, lat = truth[r.filename]
        assert GEOD.inv(r.longitude, r.latitude, lon, lat)[2] <= 3.0  # the original's fix, a few map pixels off
    assert [n for n, r in out[True].items() if r.is_fix] == [n for n, r in out[False].items() if r.is_fix]


def test_map_format_versions(small_world_map: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The new wildnav reads a version-1 map unchanged; a reader of version 1 only refuses a refreshed map (version
    2) with one clear line; version 3 is refused the same way."""
    import wildnav.mapformat.manifest as mf

    data = json.loads((small_world_map / "map.json").read_text())
    old = MapManifest.from_json(data)
    assert old.format_version == 1 and not old.layers and old.to_json()["format_version"] == 1
    layered = dict(data, format_version=2, layers=[])
    monkeypatch.setattr(mf, "READABLE_FORMAT_VERSIONS", (1,))  # what an older wildnav reads
    with pytest.raises(MapFormatError, match=r"^map format version 2 is not supported \(this wildnav reads "
                                             r"versions 1\); update wildnav"):  # fmt: skip
        MapManifest.from_json(layered)
    monkeypatch.undo()
    assert MapManifest.from_json(layered).format_version == 2
    with pytest.raises(MapFormatError, match="version 3 is not supported"):
        MapManifest.from_json(dict(data, format_version=3))


def test_bad_input_is_one_clear_error(flight: tuple[Path, Path], small_world_map: Path, tmp_path: Path) -> None:
    photos, results = flight
    rows = _rows(results)
    for r in rows:
        del r["homography"]
    old_csv = tmp_path / "old.csv"
    _write_rows(old_csv, rows)
    m = copy_map(small_world_map, tmp_path / "map")
    res = runner.invoke(tilegen_app, ["refresh", str(m), "--photos", str(photos), "--results", str(old_csv)])
    assert res.exit_code != 0 and "lacks the column(s) homography" in res.output
    res = runner.invoke(tilegen_app, ["refresh", str(m), "--photos", str(tmp_path / "nowhere"), "--results",
                                      str(results)])  # fmt: skip
    assert res.exit_code != 0 and "does not exist" in res.output
    assert not (m / LAYERS_DIR).exists()
