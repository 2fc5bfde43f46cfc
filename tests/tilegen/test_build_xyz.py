"""tilegen build from a loopback XYZ tile server: politeness, faults, cache, offline, resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import mercantile
import numpy as np
import pytest
import rasterio
from typer.testing import CliRunner

import tilegen
from tests.tilegen.tgkit import TileServer
from tilegen.build import build_map, plan_build
from tilegen.cli import app
from wildnav.errors import InvalidInputError
from wildnav.geo import LngLatBbox, pixel_to_lonlat, xyz_ground_gsd
from wildnav.mapformat import MapFolder, sha256_file

BBOX = LngLatBbox(24.9400, 60.1700, 24.9472, 60.1736)  # ~400 x 400 m in Helsinki
BBOX_TEXT = ",".join(str(v) for v in BBOX)
SMALL = (256, 200)
FAST = {"backoff": 0.02, "retries": 3, "timeout": 30.0}  # generous: the test machine may be busy
runner = CliRunner()


def _build(ts: TileServer, out: Path, cache: Path, **kw: object) -> object:
    args = {"bbox": BBOX, "gsd": 1.0, "tile_size": SMALL, "cache_dir": cache, **FAST, **kw}
    return build_map([ts.url], out, **args)  # type: ignore[arg-type]


def _check_pixels_encode_zxy(out: Path, zoom: int, tms: bool = False) -> int:
    """Sample pixels far from source-tile edges: their colour must be the z/x/y of the tile under them."""
    m = MapFolder(out).load()
    checked = 0
    for t in m.tiles:
        with rasterio.open(out / t.file) as ds:
            rgb, mask = ds.read(), ds.dataset_mask() > 0
            for py in range(10, ds.height, 37):
                for px in range(10, ds.width, 41):
                    if not mask[py, px]:
                        continue
                    lon, lat = pixel_to_lonlat(ds.transform, ds.crs, px + 0.5, py + 0.5)
                    tile = mercantile.tile(float(lon), float(lat), zoom)
                    b = mercantile.bounds(tile)
                    fx = (float(lon) - b.west) / (b.east - b.west)
                    fy = (b.north - float(lat)) / (b.north - b.south)
                    if min(fx, 1 - fx, fy, 1 - fy) < 0.03:
                        continue  # bilinear blends neighbouring tiles here
                    y = (1 << zoom) - 1 - tile.y if tms else tile.y
                    assert tuple(rgb[:, py, px]) == (tile.x % 256, y % 256, (10 * zoom) % 256), (t.id, px, py)
                    checked += 1
    return checked


def test_xyz_build_polite_and_correct(tmp_path: Path, tile_server: TileServer) -> None:
    tile_server.delay = 0.03
    report = _build(tile_server, tmp_path / "map", tmp_path / "cache")
    assert report.complete and report.tiles_written == report.planned == 6  # type: ignore[attr-defined]
    reqs = tile_server.requests
    assert reqs and {r["ua"] for r in reqs} == {tilegen.USER_AGENT}
    assert all(r["cache_control"] is None for r in reqs)
    assert tile_server.max_in_flight <= 2
    assert len({r["zxy"] for r in reqs}) == len(reqs), "each source tile is fetched once"
    m = MapFolder(tmp_path / "map").load()
    assert m.settings["zoom"] == 17 and m.crs == "EPSG:32635" and m.gsd_m == 1.0
    assert _check_pixels_encode_zxy(tmp_path / "map", 17) > 20
    # a second build (other folder, same cache) makes zero requests
    tile_server.reset()
    again = _build(tile_server, tmp_path / "map2", tmp_path / "cache")
    assert again.complete and tile_server.requests == []  # type: ignore[attr-defined]
    assert {p.name: sha256_file(p) for p in (tmp_path / "map" / "tiles").iterdir()} == {
        p.name: sha256_file(p) for p in (tmp_path / "map2" / "tiles").iterdir()
    }
    # --offline works with the server stopped
    tile_server.stop()
    r = runner.invoke(app, ["build", "-s", tile_server.url, "-o", str(tmp_path / "map3"), "--bbox", BBOX_TEXT,
                            "--gsd", "1", "--tile-size", "256x200", "--cache-dir", str(tmp_path / "cache"),
                            "--offline"])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert MapFolder(tmp_path / "map3").load().complete


def test_concurrency_cap_holds_with_workers(tmp_path: Path, tile_server: TileServer) -> None:
    tile_server.delay = 0.05
    report = _build(tile_server, tmp_path / "map", tmp_path / "cache", workers=2, max_connections=2)
    assert report.complete  # type: ignore[attr-defined]
    assert 1 <= tile_server.max_in_flight <= 2


def test_faults_are_survived(tmp_path: Path, tile_server: TileServer) -> None:
    plan = plan_build([tile_server.url], tmp_path / "map", bbox=BBOX, gsd=1.0, tile_size=SMALL)
    z = plan.zoom
    xs = sorted({x for t in plan.tasks for (x, _, _) in _tiles_of(t)})
    ys = sorted({y for t in plan.tasks for (_, y, _) in _tiles_of(t)})
    all_cells = [(z, x, y) for y in ys for x in xs]

    def inside(c: tuple[int, int, int]) -> bool:
        lon, lat = _tile_centre(c)
        return BBOX.west < lon < BBOX.east and BBOX.south < lat < BBOX.north

    holes = [c for c in all_cells if inside(c)][:3]
    assert len(holes) == 3
    cells = [c for c in all_cells if c not in holes]
    kinds = ["429", "503", "hang", "truncated", "html", "empty", "500"]
    for cell, kind in zip(cells, kinds, strict=False):
        tile_server.faults[cell] = [kind]
    hole_404, hole_204, hole_ph = holes
    tile_server.faults[hole_404] = ["404"]
    tile_server.faults[hole_204] = ["204"]
    tile_server.faults[hole_ph] = ["placeholder"]
    tile_server.hang_s = 4.0
    import hashlib

    ph = hashlib.sha256(tile_server.placeholder).hexdigest()
    report = _build(tile_server, tmp_path / "map", tmp_path / "cache", timeout=1.5, placeholders=(ph,))
    assert report.complete, report.messages  # type: ignore[attr-defined]
    assert report.holes == 3 or report.holes >= 3  # type: ignore[attr-defined]
    by_cell: dict[tuple, list] = {}
    for r in tile_server.requests:
        by_cell.setdefault(r["zxy"], []).append(r)
    for cell, kind in zip(cells, kinds, strict=False):
        assert len(by_cell[cell]) >= 2, (kind, by_cell[cell])  # a failure, then a retry that succeeds
        assert by_cell[cell][0]["fault"] == kind and by_cell[cell][-1]["fault"] == "", (kind, by_cell[cell])
    t429 = by_cell[cells[0]]
    assert t429[1]["t"] - t429[0]["t"] >= 0.95, "Retry-After: 1 must be honoured"
    for hole in (hole_404, hole_204, hole_ph):
        assert by_cell[hole][0]["fault"] in ("404", "204", "placeholder")  # a hole is final ...
        assert len(by_cell[hole]) == 1 or by_cell[hole][1]["fault"] == ""  # (a re-request only after a timeout)
        x, y = hole[1], hole[2]
        # ... and its pixels are masked, never black-and-valid
        lon_c, lat_c = _tile_centre(hole)
        _assert_masked_at(tmp_path / "map", lon_c, lat_c)
    # holes are cached too: a second run makes zero requests
    tile_server.reset()
    assert _build(tile_server, tmp_path / "map2", tmp_path / "cache").complete  # type: ignore[attr-defined]
    assert tile_server.requests == []
    assert x >= 0 and y >= 0


def _tiles_of(task: object) -> list[tuple[int, int, int]]:
    from affine import Affine

    from tilegen.xyz import output_tile_xyz

    return output_tile_xyz(task.crs, Affine(*task.transform), task.width, task.height, task.zoom)  # type: ignore[attr-defined]


def _tile_centre(cell: tuple[int, int, int]) -> tuple[float, float]:
    z, x, y = cell
    b = mercantile.bounds(x, y, z)
    return (b.west + b.east) / 2, (b.south + b.north) / 2


def _assert_masked_at(out: Path, lon: float, lat: float) -> None:
    from wildnav.geo import lonlat_to_pixel

    m = MapFolder(out).load()
    seen = False
    for t in m.tiles:
        with rasterio.open(out / t.file) as ds:
            px, py = lonlat_to_pixel(ds.transform, ds.crs, lon, lat)
            col, row = int(px), int(py)
            if 0 <= col < ds.width and 0 <= row < ds.height:
                seen = True
                assert not (ds.dataset_mask()[row, col]), f"{t.id} should be masked at {lon},{lat}"
                assert not ds.read()[:, row, col].any()
    assert seen or not m.tiles


def test_persistent_failure_leaves_tile_missing_then_resume(tmp_path: Path, tile_server: TileServer) -> None:
    plan = plan_build([tile_server.url], tmp_path / "map", bbox=BBOX, gsd=1.0, tile_size=SMALL)
    victim = _tiles_of(plan.tasks[0])[0]
    x, y, z = victim
    tile_server.faults[(z, x, y)] = ["500"] * 10
    out, cache = tmp_path / "map", tmp_path / "cache"
    args = ["build", "-s", tile_server.url, "-o", str(out), "--bbox", BBOX_TEXT, "--gsd", "1", "--tile-size", "256x200",
            "--cache-dir", str(cache), "--retries", "1"]  # fmt: skip
    r = runner.invoke(app, args)
    assert r.exit_code == 2, r.output
    assert "incomplete" in r.output and "resume" in r.output
    m = MapFolder(out).load()
    assert not m.complete and plan.tasks[0].tile_id in m.missing
    assert not (out / "tiles" / f"{plan.tasks[0].tile_id}.tif").exists()
    r = runner.invoke(app, [*args, "--max-missing", "1"])
    assert r.exit_code == 0, r.output  # tolerated
    tile_server.faults.clear()
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert MapFolder(out).load().complete


def test_forbidden_server_is_one_clear_error(tmp_path: Path, tile_server: TileServer) -> None:
    tile_server.always = "403"
    r = runner.invoke(app, ["build", "-s", tile_server.url, "-o", str(tmp_path / "m"), "--bbox", BBOX_TEXT,
                            "--gsd", "1", "--cache-dir", str(tmp_path / "c")])  # fmt: skip
    assert r.exit_code == 1
    last = r.output.strip().splitlines()[-1]
    assert last.startswith("error: ") and "403" in last and "Traceback" not in r.output
    assert len(tile_server.requests) <= 4  # stops at once, does not hammer the server
    m = MapFolder(tmp_path / "m").load()
    assert not m.complete and m.missing


def test_tms_row_order(tmp_path: Path, tile_server: TileServer) -> None:
    url = tile_server.url.replace("{y}", "{-y}")
    report = build_map([url], tmp_path / "map", bbox=BBOX, gsd=1.0, tile_size=SMALL, cache_dir=tmp_path / "c", **FAST)
    assert report.complete
    assert _check_pixels_encode_zxy(tmp_path / "map", 17, tms=True) > 20
    report = build_map([tile_server.url], tmp_path / "map2", bbox=BBOX, gsd=1.0, tile_size=SMALL, tms=True,
                       cache_dir=tmp_path / "c2", **FAST)  # fmt: skip
    assert report.complete and _check_pixels_encode_zxy(tmp_path / "map2", 17, tms=True) > 20


def test_bad_remote_inputs(tmp_path: Path, tile_server: TileServer) -> None:
    def err(*extra: str) -> str:
        r = runner.invoke(app, ["build", "-o", str(tmp_path / "m"), "--bbox", BBOX_TEXT, *extra])
        assert r.exit_code == 1, r.output
        return r.output.strip().splitlines()[-1]

    assert "{z}" in err("-s", f"http://127.0.0.1:{tile_server.port}/tiles/{{x}}/{{y}}.png", "--gsd", "1")
    assert "--gsd" in err("-s", tile_server.url)
    assert "does not allow" in err("-s", "osm", "--zoom", "10")
    cfg = tmp_path / "providers.json"
    cfg.write_text(json.dumps({"loop": {"url": tile_server.url, "max_zoom": 15, "attribution": "Loopback test",
                                        "licence": "CC0", "offline_allowed": True}}))  # fmt: skip
    assert "maximum zoom 15" in err("-s", "loop", "--providers", str(cfg), "--zoom", "17")
    assert "maximum zoom 15" in err("-s", "loop", "--providers", str(cfg), "--gsd", "0.5")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"x": {"url": tile_server.url, "colour": "red"}}))
    assert "unknown keys" in err("-s", "x", "--providers", str(bad), "--zoom", "3")
    assert tile_server.requests == []


def test_provider_from_user_config_file(tmp_path: Path, tile_server: TileServer, monkeypatch) -> None:
    cfg = tmp_path / "xdg-config" / "tilegen" / "providers.json"
    cfg.parent.mkdir(parents=True)
    cfg.write_text(json.dumps({"loop": {"url": tile_server.url, "max_zoom": 17, "attribution": "Loopback test",
                                        "licence": "CC0", "offline_allowed": True}}))  # fmt: skip
    # neither --gsd nor --zoom: a registered provider's maximum zoom is used
    report = build_map(["loop"], tmp_path / "map", bbox=BBOX, tile_size=SMALL, cache_dir=tmp_path / "c", **FAST)
    assert report.complete
    m = MapFolder(tmp_path / "map").load()
    assert m.settings["zoom"] == 17 and m.gsd_m == pytest.approx(xyz_ground_gsd(17, BBOX.center[1]), abs=1e-4)
    assert m.sources[0]["attribution"] == "Loopback test"
    assert "Loopback test" in (tmp_path / "map" / "ATTRIBUTION.txt").read_text()
    with rasterio.open(tmp_path / "map" / m.tiles[0].file) as ds:
        assert ds.tags()["TIFFTAG_COPYRIGHT"] == "Loopback test"
    assert (tmp_path / "c" / "loop" / "17").is_dir()


def test_dry_run_and_yes_threshold(tmp_path: Path, tile_server: TileServer) -> None:
    base = ["build", "-s", tile_server.url, "-o", str(tmp_path / "m"), "--bbox", BBOX_TEXT, "--gsd", "1",
            "--tile-size", "256x200", "--cache-dir", str(tmp_path / "c")]  # fmt: skip
    r = runner.invoke(app, [*base, "--dry-run"])
    assert r.exit_code == 0 and "zoom 17" in r.output and "tiles to fetch" in r.output
    assert tile_server.requests == [] and not (tmp_path / "m").exists()
    r = runner.invoke(app, [*base, "--dry-run", "--json"])
    plan = json.loads(r.output)
    assert plan["source_tiles"] > 5 and plan["output_tiles"] == 6 and plan["bytes_estimate"] > 0
    r = runner.invoke(app, [*base, "--max-source-tiles", "5"])
    assert r.exit_code == 1 and "--yes" in r.output and tile_server.requests == []
    r = runner.invoke(app, ["-q", *base, "--max-source-tiles", "5", "--yes"])
    assert r.exit_code == 0, r.output


def test_wms_source(tmp_path: Path, tile_server: TileServer) -> None:
    url = f"wms:http://127.0.0.1:{tile_server.port}/wms?LAYERS=ortho&FORMAT=image/png"
    report = build_map([url], tmp_path / "map", bbox=BBOX, gsd=1.0, tile_size=SMALL, cache_dir=tmp_path / "c", **FAST)
    assert report.complete
    q = tile_server.requests[0]["path"].lower()
    assert "request=getmap" in q and "crs=epsg%3a3857" in q and "layers=ortho" in q
    assert _check_pixels_encode_zxy(tmp_path / "map", 17) > 20


def test_invalid_plan_args() -> None:
    with pytest.raises(InvalidInputError):
        plan_build(["http://127.0.0.1:1/{z}/{x}/{y}.png"], Path("x"), gsd=1.0)  # no bbox


@pytest.mark.slow
def test_killed_build_resumes_byte_identical(tmp_path: Path, tile_server: TileServer) -> None:
    bbox = "24.9400,60.1700,24.9490,60.1745"
    base = [sys.executable, "-m", "tilegen", "-q", "build", "-s", tile_server.url, "--bbox", bbox, "--gsd", "1",
            "--tile-size", "256x200", "--cache-dir", str(tmp_path / "cache")]  # fmt: skip
    # the reference: an uninterrupted build (its own cache, so it fetches everything too)
    ref = subprocess.run([*base[:-1], str(tmp_path / "refcache"), "-o", str(tmp_path / "ref")],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert ref.returncode == 0, ref.stderr
    tile_server.delay = 0.08
    out = tmp_path / "map"
    proc = subprocess.Popen([*base, "-o", str(out)], stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        done = list((out / "tiles").glob("r*.tif")) if (out / "tiles").is_dir() else []
        if len(done) >= 2:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    m = MapFolder(out).load()
    assert not m.complete and m.missing, "the manifest must say what is missing"
    tile_server.delay = 0.0
    resumed = subprocess.run([*base, "-o", str(out), "--resume"], capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    ref_h = {p.name: sha256_file(p) for p in (tmp_path / "ref" / "tiles").iterdir()}
    got_h = {p.name: sha256_file(p) for p in (out / "tiles").iterdir()}
    assert got_h == ref_h and len(ref_h) >= 6
    assert MapFolder(out).load().complete
    np.testing.assert_equal(len(MapFolder(out).load().tiles), len(ref_h))

    # Ctrl-C: exit 130, whole tiles only, a manifest listing what is missing; a re-run completes it. Its own
    # empty cache: from the first build's (now full) cache the rest of the map renders faster than the signal
    # lands, and the build exits 0
    tile_server.delay = 0.08
    out2 = tmp_path / "map2"
    interrupted = [*base[:-1], str(tmp_path / "cache2")]
    # as from a terminal: a runner started in the background (`cmd &`, nohup) has SIGINT ignored, its children
    # inherit that, and Python then installs no KeyboardInterrupt handler
    code = ("import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "runpy.run_module('tilegen', run_name='__main__', alter_sys=True)")
    with_sigint = [sys.executable, "-c", code, *interrupted[3:]]
    proc = subprocess.Popen([*with_sigint, "-o", str(out2)], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (
        (out2 / "tiles").is_dir() and len(list((out2 / "tiles").glob("r*.tif"))) >= 2
    ):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert not [p for p in (out2 / "tiles").iterdir() if p.name.startswith(".")]
    m2 = MapFolder(out2).load()
    assert not m2.complete and m2.missing
    assert all(sha256_file(out2 / t.file) == ref_h[Path(t.file).name] for t in m2.tiles)
    tile_server.delay = 0.0
    assert subprocess.run([*interrupted, "-o", str(out2)], capture_output=True, timeout=120).returncode == 0
    assert {p.name: sha256_file(p) for p in (out2 / "tiles").iterdir()} == ref_h
