"""``wildnav mavlink-check URL``: connect, print what the autopilot sends, fail when nothing arrives."""

from __future__ import annotations

import time

import typer

from wildnav.cli.app import app
from wildnav.clikit import EXIT_FAILURE, cli_errors


@app.command("mavlink-check")
@cli_errors
def mavlink_check(
    url: str = typer.Argument(..., help="pymavlink connection: udpin:0.0.0.0:14551, udpout:HOST:PORT, tcp:HOST:PORT, "
                              "/dev/ttyAMA0,921600."),
    timeout: float = typer.Option(5.0, "--timeout", min=0.1, help="Fail when nothing arrives within this many s."),
    listen: float = typer.Option(3.0, "--listen", min=0.0, help="Once heard, keep listening this long to see "
                                 "attitude and altitude."),
    sysid: int = typer.Option(1, "--sysid", min=1, max=255, help="Our MAVLink system id."),
    compid: int = typer.Option(191, "--compid", min=1, max=255, help="Our component id (191 = onboard computer)."),
) -> None:
    """Connect to an autopilot, send our heartbeat, print its heartbeat, attitude and altitude; exit 1 if silent."""
    from wildnav.mavlink import MavlinkLink


    link = MavlinkLink(url, source_system=sysid, source_component=compid)
    typer.echo(f"connecting to {url} (as {sysid}/{compid}); waiting up to {timeout:g} s", err=True)
    with link:
        deadline = time.monotonic() + timeout
        while not link.stats.received and time.monotonic() < deadline:
            time.sleep(0.05)
        if not link.stats.received:
            typer.echo(f"error: nothing received from {url} in {timeout:g} s", err=True)
            raise typer.Exit(EXIT_FAILURE)
        end = time.monotonic() + listen
        while time.monotonic() < end and not _complete(link):
            time.sleep(0.05)
        for line in report(link):
            typer.echo(line)


def _complete(link) -> bool:  # type: ignore[no-untyped-def]
    r = link.stats.received
    return bool(r["HEARTBEAT"] and r["ATTITUDE"] and (r["GLOBAL_POSITION_INT"] or r["DISTANCE_SENSOR"]))


def report(link) -> list[str]:  # type: ignore[no-untyped-def]
    """Human-readable lines of what the link heard."""
    mavutil = link._mavutil
    m = mavutil.mavlink
    lines = []
    hb = link.stats.last_heartbeat
    if hb:
        mav_type = m.enums["MAV_TYPE"][hb["type"]].name if hb["type"] in m.enums["MAV_TYPE"] else hb["type"]
        autopilot = m.enums["MAV_AUTOPILOT"].get(hb["autopilot"])
        lines.append(f"heartbeat: system {hb['sysid']} component {hb['compid']}, {mav_type}, "
                     f"{autopilot.name if autopilot else hb['autopilot']}")  # fmt: skip
    else:
        lines.append("heartbeat: none from an autopilot")
    tel = link.telemetry
    att = tel.latest("attitude")
    lines.append(f"attitude: roll {att[1][0]:.1f} pitch {att[1][1]:.1f} yaw {att[1][2]:.1f} deg" if att
                 else "attitude: none (ATTITUDE not received)")  # fmt: skip
    parts = []
    for kind, label in (("relative_alt", "above home"), ("range", "rangefinder"), ("terrain", "above terrain"),
                        ("alt_msl", "MSL")):  # fmt: skip
        v = tel.latest(kind)
        if v is not None:
            parts.append(f"{label} {v[1][0]:.1f} m")
    lines.append("altitude: " + (", ".join(parts) if parts else "none (GLOBAL_POSITION_INT/DISTANCE_SENSOR/ALTITUDE "
                                                                "not received)"))  # fmt: skip
    counts = ", ".join(f"{k} {v}" for k, v in sorted(link.stats.received.items()))
    lines.append(f"messages: {counts}")
    return lines
