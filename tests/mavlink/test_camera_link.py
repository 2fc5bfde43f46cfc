"""``wildnav run --camera VIDEO --rate HZ --mavlink``: live frames (newest only), telemetry from the peer, link loss."""

from __future__ import annotations

import csv
import threading
import time
from datetime import datetime

from typer.testing import CliRunner

from tests.mavlink.mavkit import VIDEO_FPS, VIDEO_S, AutopilotPeer
from wildnav.cli import app as wildnav_app
from wildnav.geo import distance_m

RATE_HZ = 2.0


def run_camera(map_dir, video, out, url) -> object:
    return CliRunner().invoke(wildnav_app, [
        "run", "--map", str(map_dir), "--extractor", "sift", "--out", str(out), "--camera", str(video),
        "--rate", str(RATE_HZ), "--camera-model", "h20t", "--mavlink", url, "--mavlink-max-age", "0.5",
        "--no-track", "--mavlink-rate", "0",  # one GPS_INPUT per photo (the 5 Hz bridge: test_gpsbridge.py)
    ])  # fmt: skip


def unix(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def test_camera_frames_at_a_rate_newest_only_with_telemetry(small_world_map, hover_video, tmp_path):
    video, truth = hover_video
    out = tmp_path / "r.csv"
    with AutopilotPeer(yaw_deg=float(truth["heading_deg"]), relative_alt_m=float(truth["altitude_m"])) as peer:
        t0 = time.time()
        res = run_camera(small_world_map, video, out, peer.url)
        wall = time.time() - t0
        assert res.exit_code == 0, res.output
        time.sleep(0.2)
        got = [r.msg for r in peer.messages("GPS_INPUT")]
        speeds = [r.msg for r in peer.messages("VISION_SPEED_ESTIMATE")]
    table = list(csv.DictReader(out.open()))
    assert "frames read" in res.output
    # visual odometry is on by default with --camera and --mavlink: the hovering camera's ground velocity is ~0
    assert "velocities sent" in res.output
    assert len(speeds) >= VIDEO_S, len(speeds)  # 5 Hz nominal; a loaded machine gives fewer
    assert all(abs(m.x) < 0.2 and abs(m.y) < 0.2 and m.covariance[0] > 0 for m in speeds), speeds[:3]
    # the 5 s video at 2 Hz: about 10 frames (a frame is never localized twice, never queued)
    assert VIDEO_S * RATE_HZ / 2 <= len(table) <= VIDEO_S * RATE_HZ + 2, [r["filename"] for r in table]
    idx = [int(r["filename"].split("_")[1]) for r in table]
    assert idx == sorted(set(idx))
    assert max(idx) >= (VIDEO_S - 1.5) * VIDEO_FPS  # it kept up to the end of the video
    ages = [float(r["frame_age_s"]) for r in table]
    loc = [float(r["time_s"]) for r in table]
    for i, age in enumerate(ages):  # the goal: at most one period plus the (previous) localization time
        assert 0.0 <= age <= 1.0 / RATE_HZ + (loc[i - 1] if i else 0.0) + 0.05, (i, ages, loc)
    # newest frame only: at most about one source frame old (but the video's last frame, taken after the file
    # ended, waited for the rate like any frame would without a newer one)
    live = ages[:-1] if idx[-1] == round(VIDEO_S * VIDEO_FPS) - 1 else ages
    assert max(live) <= 1.0 / VIDEO_FPS + 0.25, ages
    times = [unix(r["capture_time"]) for r in table]  # stamped on arrival
    assert all(t0 - 1 <= t <= t0 + wall for t in times)
    assert len(table) <= wall * RATE_HZ + 1  # taken at the rate, not faster
    fixes = [r for r in table if r["status"] == "fix"]
    assert len(fixes) >= len(table) - 1
    assert {(r["heading_source"], r["attitude_source"], r["height_source"]) for r in table} == {("mavlink",) * 3}
    for r in fixes:
        assert distance_m(float(r["longitude"]), float(r["latitude"]), float(truth["longitude"]),
                          float(truth["latitude"])) < 10.0  # fmt: skip
    sent = [m for m in got if m.fix_type == 3]
    assert [round(m.lat) for m in sent] == [round(float(r["latitude"]) * 1e7) for r in fixes]
    for m, r in zip(sent, fixes, strict=True):  # GPS_INPUT.time_usec is the frame's arrival
        assert abs(m.time_usec / 1e6 - unix(r["capture_time"])) < 0.002


def test_lost_link_never_stops_localization_and_resumes_by_itself(small_world_map, hover_video, tmp_path):
    video, truth = hover_video
    out = tmp_path / "r.csv"
    peer = AutopilotPeer(yaw_deg=float(truth["heading_deg"]), relative_alt_m=float(truth["altitude_m"])).start()
    marks: dict[str, float] = {}

    def outage() -> None:  # after the first fix the autopilot goes away for 2 s, then comes back on the same port
        end = time.monotonic() + 30.0
        while not peer.messages("GPS_INPUT") and time.monotonic() < end:
            time.sleep(0.02)
        time.sleep(0.3)
        marks["down"] = time.time()
        peer.stop()
        time.sleep(2.0)
        marks["up"] = time.time()
        peer.start()

    th = threading.Thread(target=outage)
    th.start()
    try:
        res = run_camera(small_world_map, video, out, peer.url)
        th.join()
        time.sleep(0.2)
        after = [r for r in peer.messages("GPS_INPUT") if r.t > marks["up"]]
        beats_after = [r for r in peer.messages("HEARTBEAT") if r.t > marks["up"]]
        before = [r for r in peer.messages("GPS_INPUT") if r.t < marks["down"]]
    finally:
        th.join()
        peer.stop()
    assert res.exit_code == 0, res.output
    table = list(csv.DictReader(out.open()))
    times = [unix(r["capture_time"]) for r in table]
    assert len(table) >= 6  # localization went on through the outage: rows before, during and after
    during = [r for r, t in zip(table, times, strict=True) if marks["down"] + 0.6 < t < marks["up"]]
    assert during and all(r["heading_source"] == "none" for r in during)  # no telemetry: said so
    assert all(r["status"] in ("fix", "no_fix:low_confidence") or r["status"].startswith("no_fix") for r in during)
    late = [r for r, t in zip(table, times, strict=True) if t > marks["up"] + 1.3]
    assert late and all(r["heading_source"] == "mavlink" for r in late)  # telemetry is back by itself
    assert before and after and beats_after  # GPS_INPUT before the outage and again after it
    assert "0 reconnects" in res.output  # UDP needs no reconnection
