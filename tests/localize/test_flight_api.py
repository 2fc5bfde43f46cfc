"""``wildnav.flight``: a flight through the Python API gives what ``wildnav run`` gives on the same photos."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tests.localize.localize_synth import GSD
from wildnav.cli import app
from wildnav.errors import InvalidInputError
from wildnav.flight import FlightOptions, FlightSession
from wildnav.geo import distance_m
from wildnav.results import results_csv_text

ORDER = ["p1.jpg", "p2.jpg", "p3.jpg", "p4.jpg", "corrupt.jpg"]  # capture-time order, the photo without a time last


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _cell(value: float | None) -> str:
    return "" if value is None else f"{value:.8f}"


def test_flight_from_python_matches_wildnav_run(sift_map: Path, flight, tmp_path: Path, capfd):
    folder, truth_csv, truth = flight
    out = tmp_path / "api.csv"
    options = FlightOptions(extractor="sift", out=out, truth=truth_csv)
    results = FlightSession(sift_map, options, [folder]).run()
    assert capfd.readouterr() == ("", "")  # no stray output from the library

    # the CSV, read back, holds the returned results, row for row
    rows = _rows(out)
    assert [r["filename"] for r in rows] == [r.filename for r in results] == ORDER
    for row, res in zip(rows, results, strict=True):
        assert row["status"] == res.status
        assert (row["latitude"], row["longitude"]) == (_cell(res.latitude), _cell(res.longitude))
        assert row["error_m"] == ("" if res.error_m is None else f"{res.error_m:.2f}")
    by = {r.filename: r for r in results}
    for name in ("p1.jpg", "p2.jpg", "p3.jpg"):  # fixes within what the run-CLI tests allow of the truth
        r = by[name]
        assert r.status == "fix", r
        lon, lat = truth[name]
        assert distance_m(r.longitude, r.latitude, lon, lat) <= 2 * GSD
    assert by["p1.jpg"].error_m <= 2 * GSD and by["p2.jpg"].error_m is None  # p2 has no row in the truth CSV
    assert by["p4.jpg"].status.startswith("no_fix:") and by["p4.jpg"].latitude is None  # outside the map
    assert by["corrupt.jpg"].status == "no_fix:unreadable_image"
    # without plots the session forgets each fix's inlier pairs; its sigma and homography stay in the CSV
    fix_rows = [row for row in rows if row["status"] == "fix"]
    assert fix_rows and all(row["sigma_m"] and len(row["homography"].split()) == 9 for row in fix_rows)
    assert all(len(r.detail.photo_points) == 0 for r in results if r.detail is not None)

    # wildnav run on the same photos: the same statuses and positions
    cli_out = tmp_path / "cli.csv"
    args = ["run", "--map", str(sift_map), "--photos", str(folder), "--out", str(cli_out), "--extractor", "sift"]
    res = CliRunner().invoke(app, [*args, "--truth", str(truth_csv), "--no-progress"])
    assert res.exit_code == 0, res.output
    keys = ("filename", "status", "latitude", "longitude", "heading_deg", "inliers", "tile", "error_m")
    assert [[r[k] for k in keys] for r in _rows(cli_out)] == [[r[k] for k in keys] for r in rows]


def test_messages_go_to_the_echo_hook_as_wildnav_run_prints_them(sift_map: Path, flight, tmp_path: Path):
    folder, truth_csv, _ = flight
    said: list[tuple[str, bool]] = []
    options = FlightOptions(extractor="sift", out=tmp_path / "r.csv", truth=truth_csv)
    FlightSession(sift_map, options, [folder], echo=lambda text, err: said.append((text, err))).run()
    stdout = [text for text, err in said if not err]
    stderr = [text for text, err in said if err]
    assert stdout[0] == "photos: 5   fixes: 3   with truth: 3" and stdout[-1] == f"results: {tmp_path / 'r.csv'}"
    assert stderr[0].startswith("map map_sift: ") and stderr[0].endswith("; 5 photos")
    assert any(t.startswith("warning: cannot read image") for t in stderr)
    assert stderr[-1] == f"warning: 2 photo(s) have no row in {truth_csv}: p2.jpg, corrupt.jpg"


def test_a_python_loop_of_process_steps(sift_map: Path, flight, tmp_path: Path):
    folder, _, truth = flight
    with FlightSession(sift_map, FlightOptions(extractor="sift", track=True)) as session:
        fixes = [session.process(folder / name) for name in ORDER[:3]]
    assert [r.status for r in fixes] == ["fix"] * 3
    assert fixes[0] is session.results[0] and len(session.results) == 3
    assert fixes[2].extra["speed_mps"] is not None  # tracked: a velocity from the second fix on
    for r in fixes:
        lon, lat = truth[r.filename]
        assert distance_m(r.longitude, r.latitude, lon, lat) <= 2 * GSD
        assert r.error_m is None  # no truth given, and the photos carry no EXIF GPS
    assert session.summary().lines()[0] == "photos: 3   fixes: 3   with truth: 0"
    assert not list(tmp_path.iterdir())  # no out: no CSV
    with pytest.raises(RuntimeError, match="closed"):
        session.process(folder / "p4.jpg")


def test_the_csv_after_each_photo_holds_every_row_so_far(sift_map: Path, flight, tmp_path: Path):
    folder, _, _ = flight
    out = tmp_path / "r.csv"
    with FlightSession(sift_map, FlightOptions(extractor="sift", track=True, out=out)) as session:
        for i, name in enumerate(ORDER, 1):
            session.process(folder / name)
            assert out.read_text() == results_csv_text(session.results)  # rows rendered once, as a full render
            assert [r["filename"] for r in _rows(out)] == ORDER[:i]
    assert out.read_text() == results_csv_text(session.results)


def test_bad_options_fail_before_the_map_loads(flight, tmp_path: Path):
    folder, _, _ = flight
    nomap = tmp_path / "nomap"  # never opened: every check comes first
    with pytest.raises(InvalidInputError, match="--format"):
        FlightSession(nomap, FlightOptions(fmt="xml"), [folder])
    with pytest.raises(InvalidInputError, match="LAT,LON,RADIUS_M"):
        FlightSession(nomap, FlightOptions(prior="1,2"), [folder])
    with pytest.raises(InvalidInputError, match="no photos found"):
        FlightSession(nomap, FlightOptions(), [])
    FlightSession(nomap, FlightOptions(prior="60.4,22.3,500"))  # no photos yet: a loop of process() steps
