"""``wildnav run --follow DIR``: a photo written into the folder while the command runs is localized."""

from __future__ import annotations

import csv
import shutil
import threading
import time

from typer.testing import CliRunner

from tests.scale.scalekit import write_in_two_halves
from wildnav.cli import app as wildnav_app
from wildnav.results import RESULT_COLUMNS


def test_follow_processes_a_photo_written_while_running(small_world_map, sift_flight, tmp_path):
    map_dir, shots = small_world_map, sift_flight
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    shutil.copy(shots[0], inbox / shots[0].name)

    def camera():  # the second photo arrives while `wildnav run --follow` is already running, written slowly
        time.sleep(2.0)
        data = shots[1].read_bytes()
        write_in_two_halves(inbox / shots[1].name, data, 0.7)

    writer = threading.Thread(target=camera)
    writer.start()
    out = tmp_path / "results.csv"
    res = CliRunner().invoke(wildnav_app, ["run", "--map", str(map_dir), "--extractor", "sift", "--follow",
                                           str(inbox), "--follow-timeout", "6", "--out", str(out), "--no-progress"])
    writer.join()
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader(out.open()))
    assert [r["filename"] for r in rows] == [shots[0].name, shots[1].name]
    header = next(csv.reader(out.open()))
    issue4 = ["filename", "status", "latitude", "longitude", "heading_deg", "confidence", "inliers", "tile",
              "error_m", "true_latitude", "true_longitude", "time_s"]
    assert header[:12] == issue4 and header[12:15] == ["speed_mps", "course_deg", "sigma_m"]
    assert header[15:] == ["layer", "homography"]  # issue 22, appended
    assert tuple(header) == RESULT_COLUMNS
    lines = [ln for ln in res.output.splitlines() if ln.startswith(shots[1].name)]
    assert lines, res.output  # one line printed per photo as it is processed
