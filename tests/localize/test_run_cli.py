"""``wildnav run`` end to end: photo files with DJI metadata, truth, outputs, bad input, exit codes."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.localize.localize_synth import GSD
from wildnav.cli import app
from wildnav.results import RESULT_COLUMNS, WILDNAV_COLUMNS, read_truth

runner = CliRunner()


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_run_end_to_end(sift_map: Path, flight, tmp_path: Path):
    folder, truth_csv, truth = flight
    out = tmp_path / "results.csv"
    res = runner.invoke(
        app,
        [
            "run",
            "--map",
            str(sift_map),
            "--photos",
            str(folder),
            "--out",
            str(out),
            "--extractor",
            "sift",
            "--truth",
            str(truth_csv),
            "--geojson",
            str(tmp_path / "track.geojson"),
            "--plots",
            str(tmp_path / "plots"),
            "--no-progress",
        ],
    )
    assert res.exit_code == 0, res.output
    with open(out, newline="") as fh:
        header = next(csv.reader(fh))
    assert tuple(header) == RESULT_COLUMNS
    rows = _rows(out)
    # capture-time order first, the photo without a time (corrupt) last
    assert [r["filename"] for r in rows] == ["p1.jpg", "p2.jpg", "p3.jpg", "p4.jpg", "corrupt.jpg"]
    by = {r["filename"]: r for r in rows}
    for name in ("p1.jpg", "p3.jpg"):
        r = by[name]
        assert r["status"] == "fix", r
        assert float(r["error_m"]) <= 2 * GSD
        assert float(r["true_latitude"]) == pytest.approx(truth[name][1], abs=1e-7)
        assert 0.5 <= float(r["confidence"]) <= 1.0 and int(r["inliers"]) > 0 and r["tile"]
    assert by["p2.jpg"]["status"] == "fix" and by["p2.jpg"]["error_m"] == "" and by["p2.jpg"]["true_latitude"] == ""
    assert by["p4.jpg"]["status"].startswith("no_fix:") and by["p4.jpg"]["latitude"] == ""
    assert by["corrupt.jpg"]["status"] == "no_fix:unreadable_image"
    assert "no row in" in res.output and "p2.jpg" in res.output  # the missing truth row is reported
    assert "cannot read image" in res.output
    assert "photos: 5" in res.output and "fixes: 3" in res.output and "within 10 m" in res.output
    gj = json.loads((tmp_path / "track.geojson").read_text())
    kinds = {f["properties"]["kind"] for f in gj["features"]}
    assert {"fix", "truth", "track", "footprint"} <= kinds
    plots = tmp_path / "plots"
    for name in ("track.png", "error_per_photo.png", "error_cdf.png"):
        assert (plots / name).stat().st_size > 1000
    assert len(list((plots / "matches").glob("*_match.jpg"))) >= 3
    assert not list(tmp_path.glob(".*part*"))  # atomic writes left nothing behind


def test_format_wildnav_has_the_original_columns(sift_map: Path, flight, tmp_path: Path):
    folder, truth_csv, _ = flight
    out = tmp_path / "calculated_coordinates.csv"
    args = ["run", "--map", str(sift_map), "--photos", str(folder / "p1.jpg"), str(folder / "p4.jpg")]
    args += ["--out", str(out), "--extractor", "sift", "--truth", str(truth_csv), "--format", "wildnav"]
    res = runner.invoke(app, [*args, "--no-progress", "--heading-offset", "0"])
    assert res.exit_code == 0, res.output
    with open(out, newline="") as fh:
        header = next(csv.reader(fh))
    assert tuple(header) == WILDNAV_COLUMNS
    assert header == [
        "Filename",
        "Latitude",
        "Longitude",
        "Calculated_Latitude",
        "Calculated_Longitude",
        "Latitude_Error",
        "Longitude_Error",
        "Meters_Error",
        "Corrected",
        "Matched",
    ]
    rows = _rows(out)
    assert [r["Matched"] for r in rows] == ["True", "False"]
    assert float(rows[0]["Meters_Error"]) <= 2 * GSD


def test_map_without_caches_for_the_extractor(sift_map: Path, flight, tmp_path: Path):
    folder, _, _ = flight
    res = runner.invoke(
        app, ["run", "--map", str(sift_map), "--photos", str(folder), "--out", str(tmp_path / "r.csv")]
    )  # default extractor aliked: the sift map has no aliked caches
    assert res.exit_code == 1
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "tilegen features" in lines[0]
    assert not (tmp_path / "r.csv").exists()


def test_bad_arguments(sift_map: Path, flight, tmp_path: Path):
    folder, _, _ = flight
    base = ["run", "--map", str(sift_map), "--out", str(tmp_path / "r.csv"), "--extractor", "sift"]
    res = runner.invoke(app, [*base, "--photos", str(tmp_path / "nope")])
    assert res.exit_code == 1 and "does not exist" in res.output
    res = runner.invoke(app, [*base, "--photos", str(folder), "--prior", "1,2"])
    assert res.exit_code == 1 and "LAT,LON,RADIUS_M" in res.output
    res = runner.invoke(app, [*base, "--photos", str(folder), "--format", "xml"])
    assert res.exit_code == 1 and "--format" in res.output
    res = runner.invoke(app, ["run", "--map", str(tmp_path / "nomap"), "--photos", str(folder), "--out", "x.csv"])
    assert res.exit_code == 1 and "does not exist" in res.output
    res = runner.invoke(app, ["run", "--photos", str(folder)])
    assert res.exit_code == 2  # usage error (missing --map/--out)


def test_corrupt_photo_gets_its_row_and_one_warning(sift_map: Path, flight, tmp_path: Path):
    folder, _, _ = flight
    photos = tmp_path / "photos"
    photos.mkdir()
    data = (folder / "p1.jpg").read_bytes()
    (photos / "p1.jpg").write_bytes(data)
    scan = data.index(b"\xff\xda")
    (photos / "p9.jpg").write_bytes(data[: scan + 3000] + data[scan + 3300 :])  # JPEG data cut, metadata intact
    out = tmp_path / "r.csv"
    args = ["run", "--map", str(sift_map), "--photos", str(photos), "--out", str(out), "--extractor", "sift"]
    res = runner.invoke(app, [*args, "--no-progress"])
    assert res.exit_code == 0, res.output  # a bad photo is a row, not a failed run
    by = {r["filename"]: r for r in _rows(out)}
    assert by["p1.jpg"]["status"] == "fix"
    assert by["p9.jpg"]["status"] == "no_fix:corrupt_image" and by["p9.jpg"]["latitude"] == ""
    warned = [ln for ln in res.output.splitlines() if "p9.jpg" in ln]
    assert len(warned) == 1 and warned[0].startswith("warning: corrupt image") and "libjpeg" in warned[0], warned
    assert "Traceback" not in res.output and "no fix: corrupt_image 1" in res.output


def test_truth_in_the_original_photo_metadata_layout(tmp_path: Path):
    p = tmp_path / "photo_metadata.csv"
    p.write_text(
        "Filename,Latitude,Longitude,Altitude,Gimball_Roll,Gimball_Yaw,Gimball_Pitch,Flight_Roll,Flight_Yaw,Flight_Pitch\n"
        "drone_image_1.jpg,60.403241666666666,22.462133333333334,+119.98,+0.00,-4.70,-90.30,-8.50,+1.60,-11.00\n"
        "drone_image_2.jpg,not-a-number,22.46,+120.01,+0.00,-92.60,-90.30,-1.00,-86.80,-10.90\n"
    )
    t = read_truth(p)
    assert set(t) == {"drone_image_1.jpg"}
    assert t["drone_image_1.jpg"].latitude == pytest.approx(60.403241666666666)
    bad = tmp_path / "bad.csv"
    bad.write_text("name,x,y\na,1,2\n")
    with pytest.raises(ValueError, match="filename,latitude,longitude"):
        read_truth(bad)


def test_prior_outside_the_map(sift_map: Path, flight, tmp_path: Path):
    folder, _, _ = flight
    out = tmp_path / "r.csv"
    args = ["run", "--map", str(sift_map), "--photos", str(folder / "p1.jpg"), "--out", str(out)]
    res = runner.invoke(app, [*args, "--extractor", "sift", "--prior", "10.0,10.0,500", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert _rows(out)[0]["status"] == "no_fix:outside_map"


def test_real_photo_is_read_and_gives_no_fix(sift_map: Path, shared_data: Path, tmp_path: Path):
    src = shared_data / "photos" / "H20T_DJI_0001_R.JPG"
    if not src.exists():
        pytest.skip("H20T photo absent")
    photo = src
    out = tmp_path / "r.csv"
    args = ["run", "--map", str(sift_map), "--photos", str(photo), "--out", str(out), "--extractor", "sift"]
    res = runner.invoke(app, [*args, "--no-progress"])
    assert res.exit_code == 0, res.output
    row = _rows(out)[0]
    assert row["status"].startswith("no_fix:") and row["true_latitude"] == ""  # no GPS in this file
    assert np.isfinite(float(row["time_s"]))
