"""wildnav plan (wildnav.plan): routes through localizable ground, the gap probability, the mission files."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine

from wildnav.errors import InvalidInputError
from wildnav.geo import WGS84, transformer
from wildnav.plan import Forecast, gap_exceedance, plan_transit, write_qgc_plan, write_waypoints

CRS = "EPSG:3067"
X0, Y0, SPACING = 240000.0, 6700000.0, 50.0  # top-left corner of the forecast grid, m
ROWS, COLS = 24, 32  # 1.2 x 1.6 km
WILDNAV = [sys.executable, "-c", "from wildnav.cli import main; main()"]


def write_forecast(path: Path, lake_gap: bool = True) -> Path:
    """Good ground (p 0.9) with a lake (p 0) across the middle columns; a dry corridor along the top rows unless
    ``lake_gap`` is False (then the lake spans every row)."""
    p = np.full((ROWS, COLS), 0.9, np.float32)
    p[:, 12:20] = 0.0
    if lake_gap:
        p[:3, 12:20] = 0.85
    p[0, 0] = np.nan  # a grid point without a view
    profile = {"driver": "GTiff", "width": COLS, "height": ROWS, "count": 1, "dtype": "float32", "crs": CRS,
               "transform": Affine(SPACING, 0, X0, 0, -SPACING, Y0), "nodata": float("nan")}  # fmt: skip
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(p[None])
        ds.set_band_description(1, "fix_rate")
    return path


def latlon(col: float, row: float) -> tuple[float, float]:
    lon, lat = transformer(CRS, WGS84).transform(X0 + (col + 0.5) * SPACING, Y0 - (row + 0.5) * SPACING)
    return float(lat), float(lon)


A, B = latlon(4, 8), latlon(27, 8)  # west and east of the lake, 1.15 km apart


def test_gap_exceedance_is_exact_for_independent_photos():
    rng = np.random.default_rng(0)
    for n, k in ((6, 2), (7, 3), (5, 1), (4, 5)):
        p = rng.uniform(0, 1, n)
        brute = 0.0
        for outcome in itertools.product((0, 1), repeat=n):  # 1 = fixed
            prob = np.prod([pi if o else 1 - pi for pi, o in zip(p, outcome, strict=True)])
            run = best = 0
            for o in outcome:
                run = 0 if o else run + 1
                best = max(best, run)
            brute += prob * (best >= k)
        assert gap_exceedance(p, k) == pytest.approx(brute, abs=1e-12)
    assert gap_exceedance(np.ones(10), 3) == 0.0 and gap_exceedance(np.zeros(10), 3) == 1.0


def test_the_planned_route_goes_round_the_lake_and_meets_the_gap(tmp_path):
    fc = Forecast.read(write_forecast(tmp_path / "f.tif"))
    route, straight = plan_transit(fc, A, B, speed_mps=10.0, interval_s=2.0, max_gap_s=20.0)
    assert straight.report.worst_gap_s > 35 and not straight.report.meets_gap  # 400 m of water at 10 m/s
    assert route.report.meets_gap and route.report.worst_gap_s <= 20.0
    assert route.report.length_m <= 1.3 * straight.report.length_m
    assert route.report.expected_fixes > straight.report.expected_fixes
    assert route.report.p_gap_exceeds < straight.report.p_gap_exceeds
    to_map = transformer(WGS84, CRS)
    xs, ys = to_map.transform([lo for _, lo, _ in route.photo_points], [la for la, _, _ in route.photo_points])
    crossing = [y for x, y in zip(xs, ys, strict=True) if X0 + 12 * SPACING <= x <= X0 + 20 * SPACING]
    assert crossing and all(y >= Y0 - 3 * SPACING for y in crossing)  # its photos crossed by the dry corridor
    assert route.waypoints[0] == pytest.approx(A) and route.waypoints[-1] == pytest.approx(B)


def test_where_no_route_meets_the_gap_the_best_is_kept_and_named(tmp_path):
    fc = Forecast.read(write_forecast(tmp_path / "f.tif", lake_gap=False))
    route, straight = plan_transit(fc, A, B, max_gap_s=20.0)
    assert not route.report.meets_gap and route.report.worst_gap_s <= straight.report.worst_gap_s
    assert route.report.worst_gap_at is not None
    with pytest.raises(InvalidInputError, match="off the forecast"):
        plan_transit(fc, A, (A[0] + 1.0, A[1]))


def test_keep_out_areas_are_avoided(tmp_path):
    fc = Forecast.read(write_forecast(tmp_path / "f.tif"))
    box = np.array([[X0 + 10 * SPACING, Y0], [X0 + 22 * SPACING, Y0], [X0 + 22 * SPACING, Y0 - 5 * SPACING],
                    [X0 + 10 * SPACING, Y0 - 5 * SPACING]])  # fmt: skip  (the dry corridor)
    route, _ = plan_transit(fc, A, B, max_gap_s=20.0, keep_out=[box])
    assert not route.report.meets_gap  # the corridor is closed: only the water is left
    from matplotlib.path import Path as MplPath

    assert not MplPath(box).contains_points(along_route(route.waypoints)).any()  # every 5 m, not only its corners


def test_a_keep_out_area_on_the_straight_line_is_flown_round_not_cut(tmp_path):
    from matplotlib.path import Path as MplPath

    fc = Forecast.read(write_forecast(tmp_path / "f.tif"))
    a, b = latlon(4, 3), latlon(5, 21)  # north to south, west of the lake: good ground all the way
    box = np.array([[X0 + 1.7 * SPACING, Y0 - 10.3 * SPACING], [X0 + 7.6 * SPACING, Y0 - 10.9 * SPACING],
                    [X0 + 7.2 * SPACING, Y0 - 13.4 * SPACING], [X0 + 2.1 * SPACING, Y0 - 12.8 * SPACING]])  # fmt: skip
    route, straight = plan_transit(fc, a, b, max_gap_s=20.0, keep_out=[box])
    assert MplPath(box).contains_points(along_route(straight.waypoints)).any()  # the straight line crosses it
    assert not MplPath(box).contains_points(along_route(route.waypoints, 1.0)).any()
    assert route.waypoints[0] == pytest.approx(a) and route.waypoints[-1] == pytest.approx(b)


def along_route(waypoints: list[tuple[float, float]], step_m: float = 5.0) -> np.ndarray:
    """Points every ``step_m`` along a (lat, lon) polyline, in the test CRS."""
    xs, ys = transformer(WGS84, CRS).transform([lo for _, lo in waypoints], [la for la, _ in waypoints])
    out = []
    for (x0, y0), (x1, y1) in itertools.pairwise(zip(xs, ys, strict=True)):
        n = max(int(np.hypot(x1 - x0, y1 - y0) / step_m), 1) + 1
        out.append(np.column_stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)]))
    return np.vstack(out)


# The keys QGroundControl's Plan loader requires, with their JSON types (docs.qgroundcontrol.com, "Plan File
# Format"; MissionController / SimpleMissionItem / GeoFenceController / RallyPointController load).
QGC_PLAN = {"fileType": str, "version": int, "groundStation": str, "mission": dict, "geoFence": dict,
            "rallyPoints": dict}  # fmt: skip
QGC_MISSION = {"version": int, "firmwareType": int, "vehicleType": int, "cruiseSpeed": (int, float),
               "hoverSpeed": (int, float), "plannedHomePosition": list, "items": list}  # fmt: skip
QGC_SIMPLE_ITEM = {"type": str, "autoContinue": bool, "command": int, "doJumpId": int, "frame": int, "params": list}
QGC_FENCE = {"version": int, "circles": list, "polygons": list}
QGC_FENCE_POLYGON = {"version": int, "inclusion": bool, "polygon": list}
QGC_RALLY = {"version": int, "points": list}


def test_the_mission_files_load_as_qgc_and_mavwp_read_them(tmp_path):
    fc = Forecast.read(write_forecast(tmp_path / "f.tif"))
    route, _ = plan_transit(fc, A, B)
    plan = json.loads(write_qgc_plan(tmp_path / "r.plan", route, altitude_m=120.0, speed_mps=10.0,
                                     keep_out=[[A, B, (A[0] + 0.001, A[1])]]).read_text())  # fmt: skip
    assert plan["fileType"] == "Plan" and plan["version"] == 1 and plan["groundStation"] == "QGroundControl"
    for obj, spec in ((plan, QGC_PLAN), (plan["mission"], QGC_MISSION), (plan["geoFence"], QGC_FENCE),
                      (plan["rallyPoints"], QGC_RALLY), *((i, QGC_SIMPLE_ITEM) for i in plan["mission"]["items"]),
                      *((f, QGC_FENCE_POLYGON) for f in plan["geoFence"]["polygons"])):  # fmt: skip
        for key, types in spec.items():
            assert key in obj, key
            assert isinstance(obj[key], types) and (types is bool or not isinstance(obj[key], bool)), (key, obj[key])
    number = (int, float)
    assert all(isinstance(v, number) for v in plan["mission"]["plannedHomePosition"])
    for item in plan["mission"]["items"]:
        assert all(v is None or (isinstance(v, number) and not isinstance(v, bool)) for v in item["params"])
    for fence in plan["geoFence"]["polygons"]:
        assert all(len(v) == 2 and all(isinstance(c, number) for c in v) for v in fence["polygon"])
    mission = plan["mission"]
    assert mission["version"] == 2 and mission["firmwareType"] in (3, 12) and mission["vehicleType"] == 2
    assert len(mission["plannedHomePosition"]) == 3
    items = mission["items"]
    assert len(items) == len(route.waypoints)
    for i, (item, (lat, lon)) in enumerate(zip(items, route.waypoints, strict=True)):
        assert set(item) >= {"type", "command", "frame", "params", "autoContinue", "doJumpId"}
        assert item["type"] == "SimpleItem" and item["doJumpId"] == i + 1 and item["autoContinue"] is True
        assert item["command"] == (22 if i == 0 else 16) and item["frame"] == 3
        assert len(item["params"]) == 7 and item["params"][4:] == [lat, lon, 120.0]
    fence = plan["geoFence"]["polygons"]
    assert fence[0]["inclusion"] is False and len(fence[0]["polygon"]) == 3
    assert plan["rallyPoints"]["points"] == []

    from pymavlink import mavwp

    loader = mavwp.MAVWPLoader()
    n = loader.load(str(write_waypoints(tmp_path / "r.waypoints", route, altitude_m=120.0)))
    assert n == len(route.waypoints) + 1  # the home row first
    for i, (lat, lon) in enumerate(route.waypoints, start=1):
        wp = loader.wp(i)
        assert (wp.x, wp.y, wp.z) == pytest.approx((lat, lon, 120.0), abs=1e-7)
        assert wp.command == (22 if i == 1 else 16) and wp.frame == 3


def test_the_cli_writes_everything_and_exits_1_without_a_route(tmp_path):
    f_ok, f_bad = write_forecast(tmp_path / "ok.tif"), write_forecast(tmp_path / "bad.tif", lake_gap=False)
    args = ["plan", "--map", str(tmp_path), "--from", f"{A[0]},{A[1]}", "--to", f"{B[0]},{B[1]}"]
    res = subprocess.run([*WILDNAV, *args, "--forecast", str(f_ok), "--out", str(tmp_path / "o1")],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "| planned |" in res.stdout and "| straight |" in res.stdout
    for name in ("route.plan", "route.waypoints", "route.geojson", "route.png"):
        assert (tmp_path / "o1" / name).stat().st_size > 100
    gj = json.loads((tmp_path / "o1" / "route.geojson").read_text())
    assert {f["properties"]["route"] for f in gj["features"]} == {"planned", "straight"}
    assert all(0 <= f["properties"]["fix_probability"] <= 1 for f in gj["features"] if "photo" in f["properties"])
    res = subprocess.run([*WILDNAV, *args, "--forecast", str(f_bad), "--out", str(tmp_path / "o2")],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode == 1 and "no route keeps the gaps under 20 s" in res.stderr
    assert (tmp_path / "o2" / "route.plan").is_file()  # the best route is still written
    res = subprocess.run([*WILDNAV, *args[:3], "--from", "91,0", "--to", f"{B[0]},{B[1]}", "--forecast", str(f_ok),
                          "--out", str(tmp_path / "o3")], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode != 0 and "out of range" in res.stderr and "Traceback" not in res.stderr


def test_simulate_flies_a_planned_route_at_its_speed_and_interval(small_world, tmp_path):
    from wildnav.geo import GEOD
    from wildnav.metadata import read_photo_metadata
    from wildnav.simulate import GeoSource

    with GeoSource(small_world) as src:
        lon0, lat0 = src.center_lonlat
    a = GEOD.fwd(lon0, lat0, 270.0, 60.0)[:2]
    b = GEOD.fwd(lon0, lat0, 90.0, 60.0)[:2]  # planned: 120 m west -> east
    c = GEOD.fwd(lon0, lat0, 0.0, 40.0)[:2]  # straight: 40 m south -> north
    route = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"route": "planned"},
         "geometry": {"type": "LineString", "coordinates": [list(a), list(b)]}},
        {"type": "Feature", "properties": {"route": "straight"},
         "geometry": {"type": "LineString", "coordinates": [[lon0, lat0], list(c)]}},
        {"type": "Feature", "properties": {"route": "planned", "photo": 0},
         "geometry": {"type": "Point", "coordinates": list(a)}},
    ]}  # fmt: skip
    path = tmp_path / "route.geojson"
    path.write_text(json.dumps(route))
    base = [*WILDNAV, "simulate", "--raster", str(small_world), "--route", str(path), "--width", "256",
            "--altitude", "60", "--speed", "10", "--interval", "2"]  # fmt: skip
    res = subprocess.run([*base, "--out", str(tmp_path / "p")], capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr
    photos = sorted((tmp_path / "p").glob("DJI_*.JPG"))
    assert len(photos) == 7  # 120 m every 20 m
    truth = list(csv_rows(tmp_path / "p" / "truth.csv"))
    assert all(abs((float(r["heading_deg"]) - 90.0 + 180) % 360 - 180) < 1.0 for r in truth)
    times = [read_photo_metadata(p).datetime_original for p in photos]
    assert all((t1 - t0).total_seconds() == 2.0 for t0, t1 in itertools.pairwise(times))
    res = subprocess.run([*base, "--route-name", "straight", "--out", str(tmp_path / "s")], capture_output=True,
                         text=True, timeout=180)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert len(list((tmp_path / "s").glob("DJI_*.JPG"))) == 3  # 40 m every 20 m
    truth = list(csv_rows(tmp_path / "s" / "truth.csv"))
    assert all(abs((float(r["heading_deg"]) + 180) % 360 - 180) < 1.0 for r in truth)


def csv_rows(path: Path):
    import csv

    with path.open(newline="") as fh:
        yield from csv.DictReader(fh)


def test_a_survey_crosses_the_lake_the_short_way(tmp_path):
    from wildnav.plan import plan_survey, plan_survey_direction

    fc = Forecast.read(write_forecast(tmp_path / "f.tif", lake_gap=False))  # the lake: columns 12-20, every row
    area = [latlon(2, 6), latlon(29, 6), latlon(29, 20), latlon(2, 20), latlon(2, 6)]  # (lat, lon) ring
    route, table = plan_survey(fc, area, spacing_m=100.0, speed_mps=10.0, interval_s=2.0, max_gap_s=20.0)
    assert len(table) == 12
    # lines across the lake (east-west) miss for its 400 m (40 s); lines along it (north-south) for a whole line
    assert abs((route.weight % 180) - 90) <= 15
    ns = plan_survey_direction(fc, area, 0.0, 100.0, 10.0, 2.0, 20.0)
    assert 30 <= route.report.worst_gap_s <= 50 < ns.report.worst_gap_s
    assert not route.report.meets_gap
    lats = [la for la, _ in route.waypoints]
    assert max(lats) - min(lats) > 0.005  # it covers the area's 700 m north-south
    with pytest.raises(InvalidInputError, match="--spacing"):
        plan_survey(fc, area, spacing_m=0.0)


def test_the_cli_plans_a_survey_from_a_geojson_polygon(tmp_path):
    f_ok = write_forecast(tmp_path / "ok.tif")
    ring = [[lo, la] for la, lo in (latlon(2, 6), latlon(10, 6), latlon(10, 20), latlon(2, 20), latlon(2, 6))]
    area = tmp_path / "area.geojson"
    area.write_text(json.dumps({"type": "Feature", "properties": {},
                                "geometry": {"type": "Polygon", "coordinates": [ring]}}))  # fmt: skip
    res = subprocess.run([*WILDNAV, "plan", "--map", str(tmp_path), "--area", str(area), "--spacing", "80",
                          "--forecast", str(f_ok), "--out", str(tmp_path / "o")],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr  # west of the lake: every line is on good ground
    assert "survey: lines at" in res.stdout and "north-south lines" in res.stdout
    plan = json.loads((tmp_path / "o" / "route.plan").read_text())
    assert len(plan["mission"]["items"]) >= 6
    res = subprocess.run([*WILDNAV, "plan", "--map", str(tmp_path), "--area", str(area), "--from", "60,22",
                          "--forecast", str(f_ok), "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode != 0 and "either --from and --to" in res.stderr


def test_a_survey_cuts_a_keep_out_area_out_of_its_lines_and_flies_round_it(tmp_path):
    from matplotlib.path import Path as MplPath

    from wildnav.plan import plan_survey, plan_survey_direction

    fc = Forecast.read(write_forecast(tmp_path / "f.tif"))
    area = [latlon(1, 5), latlon(11, 5), latlon(11, 21), latlon(1, 21), latlon(1, 5)]  # west of the lake, 500 x 800 m
    box = np.array([[X0 + 4.3 * SPACING, Y0 - 10.2 * SPACING], [X0 + 8.1 * SPACING, Y0 - 9.6 * SPACING],
                    [X0 + 8.4 * SPACING, Y0 - 14.3 * SPACING], [X0 + 4.6 * SPACING, Y0 - 14.9 * SPACING]])  # fmt: skip
    free, _ = plan_survey(fc, area, spacing_m=60.0)
    assert MplPath(box).contains_points(along_route(free.waypoints)).any()  # without the keep-out: over it
    route, table = plan_survey(fc, area, spacing_m=60.0, keep_out=[box])
    assert len(table) == 12 and route.report.meets_gap
    assert not MplPath(box).contains_points(along_route(route.waypoints, 1.0)).any()
    pts = along_route(route.waypoints)
    south, north = pts[pts[:, 1] < Y0 - 15 * SPACING], pts[pts[:, 1] > Y0 - 9.5 * SPACING]
    assert len(south) and len(north)  # the lines on both sides of it are still flown
    ns = plan_survey_direction(fc, area, 0.0, 60.0, 10.0, 2.0, 20.0, [box])
    assert not MplPath(box).contains_points(along_route(ns.waypoints, 1.0)).any()


def test_measured_gaps_from_a_track_csv_count_as_the_plan_counts(tmp_path):
    from wildnav.plancheck import gaps_from_fixes, measured_gaps

    rows = [("fix", "1.0"), ("no_fix:few_features", ""), ("no_fix:few_matches", ""), ("fix", "80.0"),
            ("fix", "0.5"), ("no_fix:rejected_by_track", "")]  # fmt: skip
    path = tmp_path / "results.csv"
    lines = [f"DJI_{i:04d}.JPG,{s},{e}\n" for i, (s, e) in enumerate(rows)]
    path.write_text("filename,status,error_m\n" + "".join(lines))
    m = measured_gaps(path, 2.0)
    assert (m.photos, m.fixes, m.wrong_fixes) == (6, 3, 1)  # the 80 m fix is a fix, and wrong
    assert m.worst_gap_s == 6.0 and m.worst_gap_photos == (1, 2)  # two misses between fixes: 3 intervals
    lead = gaps_from_fixes([False, False, False, True], 2.0)
    assert lead.worst_gap_s == 8.0 and lead.worst_gap_photos == (0, 2)  # from the start, as the plan counts it
    assert gaps_from_fixes([True] * 4, 2.0).worst_gap_s == 0.0
    fc = Forecast.read(write_forecast(tmp_path / "f.tif"))
    _, straight = plan_transit(fc, A, B, speed_mps=10.0, interval_s=2.0, max_gap_s=20.0)
    forecast_fixed = [pr >= 0.5 for _, _, pr in straight.photo_points]  # a flight that fixes where the forecast says
    assert gaps_from_fixes(forecast_fixed, 2.0).worst_gap_s == straight.report.worst_gap_s > 20
    with pytest.raises(InvalidInputError, match="status"):
        (tmp_path / "x.csv").write_text("a,b\n1,2\n")
        measured_gaps(tmp_path / "x.csv", 2.0)
