"""Tracking: a wrong fix injected into a straight flight is rejected; speed and course are estimated."""

from __future__ import annotations

import numpy as np
import pytest

from wildnav.prior import local_transformer
from wildnav.tracking import Track

LAT0, LON0 = 60.4, 22.45


def _flight(n: int = 30, speed: float = 10.0, course_deg: float = 60.0, dt: float = 2.0, noise: float = 4.0):
    rng = np.random.default_rng(3)
    inv = local_transformer(LAT0, LON0)
    c = np.radians(course_deg)
    out = []
    for i in range(n):
        e = speed * dt * i * np.sin(c) + rng.normal(0, noise)
        nn = speed * dt * i * np.cos(c) + rng.normal(0, noise)
        lon, lat = inv.transform(e, nn, direction="INVERSE")
        out.append((float(lat), float(lon), dt * i))
    return out


def test_wrong_fix_is_rejected_and_speed_course_estimated():
    track = Track(max_speed_mps=25.0)
    fixes = _flight()
    wrong = {12, 20}
    inv = local_transformer(LAT0, LON0)
    results = []
    for i, (lat, lon, t) in enumerate(fixes):
        if i in wrong:  # a confident wrong match 300 m off the true position
            e, n = inv.transform(lon, lat)
            lon, lat = inv.transform(e + 300.0, n - 120.0, direction="INVERSE")
        results.append(track.update(lat, lon, t, sigma_m=4.0))
    assert [i for i, r in enumerate(results) if not r.accepted] == sorted(wrong)
    last = results[-1]
    assert last.speed_mps == pytest.approx(10.0, abs=2.5)
    assert last.course_deg == pytest.approx(60.0, abs=12.0)
    assert results[0].speed_mps is None


def test_track_started_by_a_wrong_fix_recovers():
    track = Track(max_speed_mps=25.0, max_rejections=2)
    fixes = _flight(12)
    lat, lon, t = fixes[0]
    accepted = [track.update(lat + 0.02, lon, t, sigma_m=4.0).accepted]  # 2 km off: nothing to compare with
    accepted += [track.update(la, lo, tt, sigma_m=4.0).accepted for la, lo, tt in fixes[1:]]
    assert accepted[:3] == [True, False, False]  # the true fixes disagree with the wrong start, then restart
    assert all(accepted[3:])


def test_long_gap_widens_the_gate():
    track = Track(max_speed_mps=25.0)
    for lat, lon, t in _flight(5):
        track.update(lat, lon, t, sigma_m=4.0)
    lat, lon, t = _flight(40)[-1]  # 70 s later, on the same line
    assert track.update(lat, lon, t, sigma_m=4.0).accepted


def test_flight_tracker_rejects_a_wrong_fix_keeps_its_estimate_and_narrows_the_search():
    from wildnav.localize import LocalizationResult
    from wildnav.tracking import REJECTED_BY_TRACK, FlightTracker

    ft = FlightTracker(gsd_m=0.15, max_speed_mps=25.0)
    assert ft.prior_for(0.0) is None  # no prior, no fix yet: cold start
    statuses = []
    for i, (lat, lon, t) in enumerate(_flight(10)):
        if i == 6:
            lat += 0.01  # ~1.1 km north: a confident wrong match
        res = LocalizationResult(f"p{i}.jpg", "fix", latitude=lat, longitude=lon)
        ft.process(res, t)
        statuses.append(res.status)
        if i == 6:
            assert res.latitude is None and res.guess_latitude == pytest.approx(lat)
    assert statuses == ["fix"] * 6 + [REJECTED_BY_TRACK] + ["fix"] * 3
    assert res.extra["speed_mps"] == pytest.approx(10.0, abs=3.0)
    disc = ft.prior_for(20.0)
    assert disc is not None and disc.radius_m == pytest.approx(150.0 + 25.0 * 2.0)
