"""``tilegen features`` (resumable, repairs corrupt caches, refuses foreign ones), ``wildnav models``, density PNG."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from tilegen.cli import app as tilegen_app
from wildnav.cli import app as wildnav_app
from wildnav.features.cache import load_cache_file, verify_caches
from wildnav.features.density import density_grid, keypoint_density_png

runner = CliRunner()


def _run(*args):
    return runner.invoke(tilegen_app, ["features", *args, "--no-progress"])


def test_tilegen_features_computes_resumes_repairs_and_refuses(map_factory):
    folder, manifest = map_factory(rows=2, cols=2)
    r = _run("--map", str(folder.root), "--extractor", "sift", "--threads", "2")
    assert r.exit_code == 0, r.output
    assert "4 tile(s) computed" in r.output
    summary = json.loads(folder.manifest_path.read_text())["features"]["sift"]
    assert summary["tiles_cached"] == 4 and summary["keypoints_total"] > 0
    stamp = {t.id: folder.cache_path("sift", t.id).stat().st_mtime_ns for t in manifest.tiles}

    # resume: nothing to do; a truncated cache is recomputed, the others are kept untouched
    bad = folder.cache_path("sift", "r0001_c0000")
    bad.write_bytes(bad.read_bytes()[:100])
    r = _run("--map", str(folder.root), "--extractor", "sift")
    assert r.exit_code == 0, r.output
    assert "1 tile(s) computed" in r.output and "3 kept" in r.output and "1 corrupt recomputed" in r.output
    load_cache_file(bad)
    assert folder.cache_path("sift", "r0000_c0000").stat().st_mtime_ns == stamp["r0000_c0000"]
    assert verify_caches(folder, folder.load()) == []

    # a cache made with another configuration is refused, --overwrite recomputes everything
    path = folder.cache_path("sift", "r0000_c0001")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["metadata"]))
    meta["config_hash"] = "deadbeefdeadbeef"
    arrays["metadata"] = np.array(json.dumps(meta))
    np.savez(path, **arrays)
    r = _run("--map", str(folder.root), "--extractor", "sift")
    assert r.exit_code == 1 and "another configuration" in r.output and "--overwrite" in r.output
    r = _run("--map", str(folder.root), "--extractor", "sift", "--overwrite")
    assert r.exit_code == 0 and "4 tile(s) computed" in r.output, r.output


def test_unreadable_tile_is_reported_and_skipped(map_factory):
    folder, _manifest = map_factory(rows=1, cols=3, masked=False)
    folder.tile_path("r0000_c0001").write_bytes(b"corrupt")
    png = folder.root / "density.png"
    r = _run("--map", str(folder.root), "--extractor", "sift", "--density", str(png))
    assert r.exit_code == 1
    assert "error: 1 tile(s) could not be read" in r.output and "r0000_c0001" in r.output
    assert folder.cache_path("sift", "r0000_c0000").is_file() and folder.cache_path("sift", "r0000_c0002").is_file()
    assert not folder.cache_path("sift", "r0000_c0001").exists()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    grid, _extent, missing = density_grid(folder, folder.load(), "sift")
    assert missing == ["r0000_c0001"] and np.isnan(grid).any() and np.nanmax(grid) > 0


def test_density_png_of_a_cached_map(map_factory, sift):
    from wildnav.features.mapjob import compute_map_features

    folder, manifest = map_factory(rows=1, cols=2)
    compute_map_features(folder, manifest, sift)
    out = keypoint_density_png(folder, manifest, "sift", folder.root / "d.png")
    assert out.stat().st_size > 1000
    grid, _, missing = density_grid(folder, manifest, "sift")
    assert missing == [] and grid.shape == (4, 10)
    assert np.isnan(grid[:, -2:]).all() and np.nanmin(grid[:, :4]) > 0  # masked half of the last tile: no imagery
    r = runner.invoke(tilegen_app, ["preview", str(folder.root), "--density", "sift"])
    assert r.exit_code == 0, r.output
    assert (folder.root / "density_sift.png").read_bytes()[:4] == b"\x89PNG"


def test_wildnav_models_list_and_path(tmp_path, monkeypatch):
    monkeypatch.setenv("WILDNAV_MODEL_DIR", str(tmp_path))
    monkeypatch.delenv("WILDNAV_SUPERPOINT_WEIGHTS", raising=False)
    r = runner.invoke(wildnav_app, ["models", "list"])
    assert r.exit_code == 0 and "aliked-n16" in r.output and "non-commercial" in r.output
    r = runner.invoke(wildnav_app, ["models", "path", "aliked"])
    assert r.exit_code == 0 and r.output.strip().endswith("aliked-n16.pth")
    r = runner.invoke(wildnav_app, ["models", "path", "superpoint"])
    assert r.exit_code == 1 and f"{tmp_path}/superpoint_v1.pth" in r.output
    r = runner.invoke(wildnav_app, ["models", "fetch", "superpoint"])  # no network in tests: says where to put it
    assert r.exit_code == 1 and "cannot download" in r.output and "52b67086" in r.output
    assert not list(tmp_path.iterdir())


def test_models_fetch_downloads_verifies_sha256_and_refuses_a_bad_file(tmp_path, monkeypatch):
    """`wildnav models fetch` against a real HTTP server on loopback serving a stand-in weights file."""
    import dataclasses
    import functools
    import hashlib
    import http.server
    import threading

    from wildnav.features import weights as weights_mod

    served = tmp_path / "served"
    served.mkdir()
    payload = b"stand-in checkpoint bytes" * 100
    (served / "superpoint_v1.pth").write_bytes(payload)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(served))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/superpoint_v1.pth"
        spec = dataclasses.replace(weights_mod.WEIGHTS["superpoint"], url=url,
                                   sha256=hashlib.sha256(payload).hexdigest())
        monkeypatch.setitem(weights_mod.WEIGHTS, "superpoint", spec)
        monkeypatch.setenv("WILDNAV_MODEL_DIR", str(tmp_path / "models"))
        r = runner.invoke(wildnav_app, ["models", "fetch", "superpoint"])
        assert r.exit_code == 0, r.output
        assert (tmp_path / "models" / "superpoint_v1.pth").read_bytes() == payload
        (tmp_path / "models" / "superpoint_v1.pth").unlink()
        monkeypatch.setitem(weights_mod.WEIGHTS, "superpoint", dataclasses.replace(spec, sha256="0" * 64))
        r = runner.invoke(wildnav_app, ["models", "fetch", "superpoint"])
        assert r.exit_code == 1 and "expected 0000" in r.output
        assert not list((tmp_path / "models").iterdir())  # nothing half-written or unverified is kept
    finally:
        server.shutdown()
