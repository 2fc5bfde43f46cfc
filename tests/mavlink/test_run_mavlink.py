"""``wildnav run --mavlink`` against a real MAVLink peer on loopback UDP (pymavlink) playing the autopilot."""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import numpy as np
from PIL import Image
from typer.testing import CliRunner

from tests.mavlink.mavkit import AutopilotPeer
from wildnav.cli import app as wildnav_app
from wildnav.geo import distance_m
from wildnav.mavlink import GPS_EPOCH_UNIX_S, GPS_LEAP_S, HDOP_UERE_M, SATELLITES_VISIBLE
from wildnav.results import BASE_COLUMNS, LAYER_COLUMNS, LIVE_COLUMNS, RESULT_COLUMNS
from wildnav.tracking import capture_seconds


def run(map_dir: Path, out: Path, *args: str) -> object:
    res = CliRunner().invoke(wildnav_app, ["run", "--map", str(map_dir), "--extractor", "sift", "--out", str(out),
                                           "--no-progress", *args])  # fmt: skip
    return res


def rows(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(path.open()))


def settle(peer: AutopilotPeer, kind: str, n: int, timeout_s: float = 3.0) -> None:
    end = time.monotonic() + timeout_s
    while len(peer.messages(kind)) < n and time.monotonic() < end:
        time.sleep(0.02)


def test_every_fix_arrives_once_in_order_with_the_csv_position(small_world_map, mav_flight, tmp_path):
    photos, truth = mav_flight
    blank = tmp_path / "blank.jpg"  # no texture: a no_fix, with a capture time after the flight
    Image.fromarray(np.full((240, 320, 3), 128, np.uint8)).save(blank, exif=Image.open(photos[-1]).getexif())
    out = tmp_path / "r.csv"
    with AutopilotPeer() as peer:
        time.sleep(0.1)
        res = run(small_world_map, out, "--photos", *map(str, photos), str(blank), "--mavlink", peer.url, "--track",
                  "--max-speed", "80")
        assert res.exit_code == 0, res.output
        table = rows(out)
        fixes = [r for r in table if r["status"] == "fix"]
        settle(peer, "GPS_INPUT", len(table))
        got = peer.messages("GPS_INPUT")
        beats = peer.messages("HEARTBEAT")
    header = next(csv.reader(out.open()))
    assert tuple(header) == (*BASE_COLUMNS, *LIVE_COLUMNS, *LAYER_COLUMNS)  # the live columns where they were
    assert len(fixes) == len(photos), table
    gps_fixes = [r.msg for r in got if r.msg.fix_type == 3]
    assert len(gps_fixes) == len(fixes)  # each fix once
    for row, msg in zip(fixes, gps_fixes, strict=True):  # in photo order
        assert abs(msg.lat / 1e7 - float(row["latitude"])) <= 1e-7
        assert abs(msg.lon / 1e7 - float(row["longitude"])) <= 1e-7
        gps_s = capture_seconds(next(p for p in photos if p.name == row["filename"])) - GPS_EPOCH_UNIX_S + GPS_LEAP_S
        assert msg.time_week == int(gps_s // 604800)
        assert msg.time_week_ms == round((gps_s % 604800) * 1000)
        assert msg.horiz_accuracy == float(np.float32(msg.horiz_accuracy))
        assert abs(msg.horiz_accuracy - float(row["sigma_m"])) <= 0.006
        assert math.isclose(msg.hdop, msg.horiz_accuracy / HDOP_UERE_M, rel_tol=1e-5)
        assert msg.satellites_visible == SATELLITES_VISIBLE
        expected_yaw = round(float(row["heading_deg"]) * 100) % 36000 or 36000
        assert abs(msg.yaw - expected_yaw) <= 5  # the CSV rounds the heading to 0.1 deg
        assert msg.ignore_flags & 1  # no MSL altitude from the autopilot at a capture time in 2022: ignored
        err = distance_m(msg.lon / 1e7, msg.lat / 1e7, float(truth[row["filename"]]["longitude"]),
                         float(truth[row["filename"]]["latitude"]))  # fmt: skip
        assert err < 10.0
    # the tracked flight has a velocity from the second fix on; the first one's velocity is flagged ignored
    assert gps_fixes[0].ignore_flags & 8
    assert not gps_fixes[-1].ignore_flags & 8
    assert math.isclose(math.hypot(gps_fixes[-1].vn, gps_fixes[-1].ve), float(fixes[-1]["speed_mps"]), abs_tol=0.01)
    # the no_fix is reported explicitly (policy "report"): fix_type 1, every field flagged ignored, last
    assert [r.msg.fix_type for r in got] == [3, 3, 3, 1]
    assert got[-1].msg.ignore_flags == 255 and got[-1].msg.satellites_visible == 0
    assert table[-1]["status"].startswith("no_fix")
    # photos with DJI XMP: nothing is taken from the autopilot (their capture times are in 2022 anyway)
    assert {(r["heading_source"], r["attitude_source"], r["height_source"]) for r in fixes} == {("xmp",) * 3}
    assert all(float(r["mavlink_latency_s"]) >= float(r["time_s"]) for r in fixes)
    assert beats and all(b.msg.type == 18 and b.msg.autopilot == 8 for b in beats)  # ONBOARD_CONTROLLER, INVALID


def test_silent_no_fix_sends_nothing_and_no_mavlink_changes_nothing(small_world_map, tmp_path):
    blank = tmp_path / "blank.png"
    Image.fromarray(np.full((240, 320, 3), 128, np.uint8)).save(blank)
    with AutopilotPeer() as peer:
        res = run(small_world_map, tmp_path / "r.csv", "--photos", str(blank), "--mavlink", peer.url,
                  "--mavlink-no-fix", "silent")  # fmt: skip
        assert res.exit_code == 0, res.output
        time.sleep(0.3)
        assert peer.messages("GPS_INPUT") == []
        assert peer.messages("HEARTBEAT")  # the link itself was up
    res = run(small_world_map, tmp_path / "plain.csv", "--photos", str(blank))
    assert res.exit_code == 0, res.output
    assert tuple(next(csv.reader((tmp_path / "plain.csv").open()))) == RESULT_COLUMNS


def test_telemetry_fills_what_a_photo_lacks(small_world_map, mav_flight, tmp_path):
    photos, truth = mav_flight
    bare = tmp_path / "bare.png"  # the pixels only: no heading, attitude, height or capture time (mtime = now)
    Image.open(photos[1]).save(bare)
    t = truth[photos[1].name]
    with AutopilotPeer(yaw_deg=float(t["heading_deg"]), relative_alt_m=float(t["altitude_m"])) as peer:
        bare.touch()  # its capture time: telemetry comes once the run has loaded the map and started the link
        res = run(small_world_map, tmp_path / "r.csv", "--photos", str(bare), "--mavlink", peer.url,
                  "--camera-model", "h20t", "--mavlink-max-age", "30")  # fmt: skip
        assert res.exit_code == 0, res.output
        got = peer.messages("GPS_INPUT")
    row = rows(tmp_path / "r.csv")[0]
    assert (row["heading_source"], row["attitude_source"], row["height_source"]) == ("mavlink",) * 3
    assert row["status"] == "fix", row
    assert distance_m(float(row["longitude"]), float(row["latitude"]), float(t["longitude"]),
                      float(t["latitude"])) < 10.0  # fmt: skip
    assert abs((float(row["heading_deg"]) - float(t["heading_deg"]) + 180) % 360 - 180) < 5.0
    assert len(got) == 1 and got[0].msg.fix_type == 3
    assert got[0].msg.alt == 180.0 and not got[0].msg.ignore_flags & 1  # the autopilot's MSL altitude then
    # without an autopilot the same photo says so
    res = run(small_world_map, tmp_path / "n.csv", "--photos", str(bare), "--camera-model", "h20t")
    assert res.exit_code == 0, res.output
    assert "heading_source" not in rows(tmp_path / "n.csv")[0]


def test_bad_mavlink_and_camera_arguments_are_one_error_line(small_world_map, mav_flight, tmp_path):
    photos, _ = mav_flight
    for args, message in (
        (["--photos", str(photos[0]), "--mavlink", "bogus"], "not a connection string"),
        (["--photos", str(photos[0]), "--mavlink", "udpout:127.0.0.1"], "expected udpout:HOST:PORT"),
        (["--photos", str(photos[0]), "--mavlink", "/dev/nonexistent-tty,57600"], "does not exist"),
        (["--camera", str(tmp_path / "missing.avi")], "no such file"),
        (["--camera", "0", "--photos", str(photos[0])], "without --photos"),
        (["--photos", str(photos[0]), "--camera-model", "nikon"], "not a preset"),
    ):
        res = run(small_world_map, tmp_path / "r.csv", *args)
        assert res.exit_code == 1, (args, res.output)
        assert "error: " in res.output and message in res.output, (args, res.output)
    assert not (tmp_path / "r.csv").exists()
