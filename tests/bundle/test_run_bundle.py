"""wildnav run on a flight bundle (file read in place, and unpacked) gives the full map's results exactly."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tests.bundle.bundlekit import results_without_time, tilegen, wildnav


@pytest.fixture(scope="module")
def bundles(built_map: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("run_bundles")
    out = {}
    for tiles in ("none", "preview"):
        b = root / f"field-{tiles}.wnav"
        res = tilegen("pack", built_map, "--out", b, "--extractor", "sift", "--tiles", tiles, "--no-load-check")
        assert res.exit_code == 0, res.output
        out[tiles] = b
    res = tilegen("unpack", out["none"], "--out", root / "unpacked")
    assert res.exit_code == 0, res.output
    out["unpacked"] = root / "unpacked"
    return out


def _run(map_path: Path, flight: list[Path], out: Path, *extra: str) -> str:
    truth = flight[0].parent / "truth.csv"
    res = wildnav("run", "--map", map_path, "--photos", flight[0].parent, "--extractor", "sift", "--truth", truth,
                  "--out", out, "--no-progress", "--threads", "2", *extra)
    assert res.exit_code == 0, res.output
    return res.output


def test_run_on_bundle_equals_run_on_full_map(built_map: Path, bundles: dict[str, Path], flight: list[Path],
                                              tmp_path: Path) -> None:
    full = tmp_path / "full.csv"
    _run(built_map, flight, full)
    reference = results_without_time(full)
    assert reference.count("\n") == 1 + len(flight) and ",fix," in reference
    with zipfile.ZipFile(bundles["none"]) as zf:  # the bundle holds the folder's caches: int8 descriptors
        name = next(n for n in zf.namelist() if n.startswith("features/sift/") and n.endswith(".npz"))
        assert zf.read(name) == (built_map / name).read_bytes()
        with np.load(io.BytesIO(zf.read(name))) as z:
            assert z["descriptors"].dtype == np.int8
    logs = {}
    for kind in ("none", "unpacked"):
        out = tmp_path / f"{kind}.csv"
        plots = ("--plots", tmp_path / "plots_none") if kind == "none" else ()
        logs[kind] = log = _run(bundles[kind], flight, out, *plots)
        assert "ranking: tile index (" in log  # the bundle's index (its codes re-encoded from the caches)
        assert results_without_time(out) == reference, kind
    # no imagery: the track is drawn without it, match pictures are skipped, with one clear warning
    assert (tmp_path / "plots_none" / "track.png").is_file()
    assert not (tmp_path / "plots_none" / "matches").exists()
    assert "needs the map's tile imagery" in logs["none"]


def test_plots_use_the_previews(bundles: dict[str, Path], flight: list[Path], tmp_path: Path) -> None:
    _run(bundles["preview"], flight, tmp_path / "b.csv", "--plots", tmp_path / "plots_pv")
    pics = sorted((tmp_path / "plots_pv" / "matches").glob("*_match.jpg"))
    assert len(pics) == len(flight)


def test_imagery_steps_say_they_need_the_full_map(bundles: dict[str, Path], tmp_path: Path) -> None:
    for target in (bundles["unpacked"], bundles["none"]):
        res = wildnav("simulate", "--map", target, "--out", tmp_path / "sim", "--count", "2")
        assert res.exit_code == 1 and res.output.count("error:") == 1 and "tile imagery" in res.output, res.output
        res = wildnav("forecast", "--map", target, "--out", tmp_path / "fc.tif", "--extractor", "sift")
        assert res.exit_code == 1 and "tile imagery" in res.output, res.output
    assert not any((tmp_path / "sim").rglob("*"))  # nothing written


@pytest.mark.parametrize("member", ["features/sift/index.trained.faiss", "features/sift/index.lists.npy",
                                    "features/sift/r0001_c0002.npz", "features/sift/index.json", "map.json"])
def test_run_refuses_a_corrupted_bundle(bundles: dict[str, Path], flight: list[Path], tmp_path: Path,
                                        member: str) -> None:
    import shutil

    from tests.bundle.bundlekit import flip_byte

    bad = tmp_path / "bad.wnav"
    shutil.copyfile(bundles["none"], bad)
    flip_byte(bad, member)
    res = wildnav("run", "--map", bad, "--photos", flight[0], "--extractor", "sift", "--out", tmp_path / "r.csv",
                  "--no-progress")
    assert res.exit_code == 1 and member in res.output and res.output.count("error:") == 1, res.output
    assert not (tmp_path / "r.csv").exists()
