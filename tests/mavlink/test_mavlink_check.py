"""``wildnav mavlink-check URL`` against a real pymavlink peer, and when nothing answers."""

from __future__ import annotations

import time

from typer.testing import CliRunner

from tests.mavlink.mavkit import AutopilotPeer, free_udp_port
from wildnav.cli import app as wildnav_app


def test_check_prints_heartbeat_attitude_and_altitude(tmp_path):
    with AutopilotPeer(roll_deg=1.5, pitch_deg=-2.0, yaw_deg=271.0, relative_alt_m=95.0, range_m=94.2) as peer:
        res = CliRunner().invoke(wildnav_app, ["mavlink-check", peer.url, "--listen", "1"])
        beats = peer.messages("HEARTBEAT")
        requests = {round(r.msg.param1) for r in peer.messages("COMMAND_LONG") if r.msg.command == 511}
    assert res.exit_code == 0, res.output
    out = res.stdout
    assert "heartbeat: system 1 component 1, MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA" in out
    assert "attitude: roll 1.5 pitch -2.0 yaw 271.0 deg" in out
    assert "above home 95.0 m" in out and "rangefinder 94.2 m" in out and "MSL 180.0 m" in out
    assert beats and beats[0].msg.type == 18  # it announced itself as an onboard controller
    assert requests == {2, 30, 33, 132, 141}  # SET_MESSAGE_INTERVAL for SYSTEM_TIME, ATTITUDE, GLOBAL_POSITION_INT, ...


def test_check_fails_when_nothing_arrives():
    t0 = time.monotonic()
    res = CliRunner().invoke(wildnav_app, ["mavlink-check", f"udpout:127.0.0.1:{free_udp_port()}", "--timeout", "1"])
    assert res.exit_code == 1
    assert "error: nothing received from udpout:127.0.0.1:" in res.output
    assert 1.0 <= time.monotonic() - t0 < 5.0


def test_check_default_timeout_is_5_s():
    import inspect

    from wildnav.cli.mavlink_check import mavlink_check

    assert inspect.signature(mavlink_check).parameters["timeout"].default.default == 5.0


def test_check_rejects_a_bad_url():
    res = CliRunner().invoke(wildnav_app, ["mavlink-check", "udpin:nowhere"])
    assert res.exit_code == 1 and "error: --mavlink udpin:nowhere: expected udpin:HOST:PORT" in res.output


def test_check_over_a_serial_port():
    from tests.mavlink.mavkit import PtyAutopilot

    with PtyAutopilot() as ap:
        res = CliRunner().invoke(wildnav_app, ["mavlink-check", f"{ap.device},115200", "--listen", "1"])
        time.sleep(0.2)
        ours = [m for m in ap.received if m.get_type() == "HEARTBEAT"]
    assert res.exit_code == 0, res.output
    assert "MAV_TYPE_FIXED_WING" in res.stdout and "yaw 45.0 deg" in res.stdout and "above home 60.0 m" in res.stdout
    assert ours and ours[0].type == 18  # our heartbeat went out over the tty
