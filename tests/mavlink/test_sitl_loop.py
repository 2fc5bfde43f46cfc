"""ArduPilot SITL flies on wildnav's fixes alone (issue 20): the short loop (the full one is bench/bench_sitl.py).

Skipped unless an ``arducopter`` SITL binary is found (:func:`wildnav.sitl.find_sitl`: ``$WILDNAV_SITL``,
``../shared/tools/ardupilot-sitl/arducopter`` beside the checkout, or PATH). The vehicle takes off on SITL's
simulated GPS over the session's small world, ``wildnav run --camera sim:WORLD`` (default options otherwise)
feeds GPS2, GPS1 is switched off, and the EKF must follow the truth within 5 m over 10 fixes.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import pytest

from wildnav.sitl import (
    GNSS_LOSS_PARAMS,
    Sitl,
    Vehicle,
    ekf_errors,
    find_sitl,
    gnss_off,
    start_wildnav,
    stop_process,
    wait_gps2_fix,
    wait_gps_ready,
    wildnav_command,
)

SITL = find_sitl()
pytestmark = pytest.mark.skipif(SITL is None, reason="ArduPilot SITL (arducopter) is not installed")
ALTITUDE_M = 50.0
INSTANCE = 3  # ports 5790..5793: clear of a SITL someone runs at the default instance


def _fixes(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        return [r for r in csv.DictReader(fh) if r["status"] == "fix"]


def test_ekf_follows_truth_on_wildnav_fixes_alone(small_world: Path, small_world_map: Path, tmp_path: Path) -> None:
    from wildnav.simulate import GeoSource

    with GeoSource(small_world) as src:
        lon, lat = src.center_lonlat
    params = {**GNSS_LOSS_PARAMS, "EK3_GPS_CHECK": 0}  # the EKF takes GPS1 without its 10 s of checks: faster
    out = tmp_path / "fixes.csv"
    with Sitl(SITL, home=(lat, lon, 25.0), workdir=tmp_path / "sitl", instance=INSTANCE, params=params) as sitl, \
            Vehicle(sitl.url(0)) as gcs:  # fmt: skip
        wildnav = start_wildnav(wildnav_command(small_world_map, small_world, sitl.url(1), out,
                                                extra=["--extractor", "sift"]), tmp_path / "wildnav.log")  # fmt: skip
        try:
            gcs.alive = lambda: wildnav.poll() is None or pytest.fail((tmp_path / "wildnav.log").read_text()[-2000:])
            wait_gps_ready(gcs, timeout_s=60.0)
            gcs.set_mode("GUIDED")
            gcs.arm(timeout_s=20.0)
            gcs.takeoff(ALTITUDE_M, timeout_s=30.0)
            wait_gps2_fix(gcs, 2.0, timeout_s=20.0)
            gnss_off(gcs)
            off = time.time()
            gcs.wait(lambda: bool(gcs.record.gps1) and gcs.record.gps1[-1][1] < 3, 10.0, "GPS1 off")
            before = len(_fixes(out))
            gcs.wait(lambda: len(_fixes(out)) >= before + 10, 30.0, "10 wildnav fixes after GNSS off")
            end = time.time()
        finally:
            stop_process(wildnav)
    errors = [e for _, e in ekf_errors(gcs.record, off, end)]
    assert len(errors) >= 20, "too few EKF positions recorded"
    flags = [f for t, f, _, _ in gcs.record.ekf_flags if off <= t <= end]
    held = sum(1 for f in flags if f & 0x10) / max(len(flags), 1)
    assert held >= 0.9, f"the EKF had an absolute horizontal position in only {held:.0%} of its reports"
    assert max(errors) <= 5.0, f"EKF error up to {max(errors):.1f} m on wildnav's fixes"
    assert not [t for _, t in gcs.record.texts if "failsafe" in t.lower()]
