"""GNSS-free route planning: a transit from A to B through ground the drone can localize on.

The forecast (:mod:`wildnav.forecast`: ``fix_rate`` per grid point, NaN where no view was possible) is the
probability ``p`` that a photo taken there fixes. A route is scored by its photos, one every ``speed *
interval`` metres: the expected fixes ``sum(p)``, the worst gap (the longest stretch between photos with ``p >=
0.5``, in seconds and metres), and the probability that some run of misses outlasts ``max_gap_s`` when each
photo fixes independently with its ``p`` (:func:`gap_exceedance`; neighbouring photos share their ground, so
this is optimistic where the ground is uniformly poor, which the deterministic worst gap covers).

The search (:func:`plan_transit`) is scikit-image's minimum-cost path (``MCP_Geometric``) on the forecast grid,
upsampled to ``resolution_m``, with a cost per metre of ``1 + weight * (1 - p)`` (cells outside the forecast
and inside keep-out polygons are impassable). ``weight`` grows through :data:`WEIGHTS` until the route's worst
gap meets ``max_gap_s``; the straight line when it meets the gap (nothing is shorter), else the first route that
meets it wins (weights between two of them can give shorter routes, nearer poor ground: bench_plan measured one
on a real area that kept the forecast's gap and missed it in flight, so the planner stays on the coarse steps);
when none does, the route with the smallest worst gap is returned with ``meets_gap`` False and its worst stretch
named.

Writers: QGroundControl ``.plan`` (:func:`write_qgc_plan`), QGC WPL 110 ``.waypoints``
(:func:`write_waypoints`, read by Mission Planner, MAVProxy and pymavlink's ``mavwp``), GeoJSON
(:func:`write_route_geojson`) and a PNG over the heat map (:func:`plot_route`).
"""

from __future__ import annotations

import itertools
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
from affine import Affine
from pyproj import CRS

from wildnav.atomic import atomic_open, atomic_path
from wildnav.errors import InvalidInputError
from wildnav.geo import WGS84, transformer

log = logging.getLogger(__name__)
WEIGHTS = (0.0, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0)  # cost per metre of 1 - p, tried in turn
LOCALIZABLE_P = 0.5  # a photo with at least this forecast fix rate counts as an expected fix for the worst gap
MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_TAKEOFF = 16, 22
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3


@dataclass(frozen=True)
class Forecast:
    """A forecast GeoTIFF's fix rate (NaN: no view there) on its grid."""

    fix_rate: np.ndarray  # (rows, cols) float32
    transform: Affine
    crs: CRS

    @classmethod
    def read(cls, path: str | Path) -> Forecast:
        try:
            with rasterio.open(path) as ds:
                names = list(ds.descriptions or ())
                band = names.index("fix_rate") + 1 if "fix_rate" in names else 1
                return cls(ds.read(band).astype(np.float32), ds.transform, CRS.from_user_input(ds.crs))
        except rasterio.errors.RasterioIOError as exc:
            raise InvalidInputError(f"--forecast {path}: cannot read it as a GeoTIFF: {exc}") from exc

    @property
    def spacing_m(self) -> float:
        return float(abs(self.transform.a))

    def sample(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear fix rate at map coordinates (NaN outside or next to NaN)."""
        col, row = ~self.transform @ (np.asarray(x, float), np.asarray(y, float))
        c, r = np.asarray(col) - 0.5, np.asarray(row) - 0.5
        c0, r0 = np.floor(c).astype(int), np.floor(r).astype(int)
        fc, fr = c - c0, r - r0
        h, w = self.fix_rate.shape
        out = np.full(np.shape(c), np.nan, np.float64)
        ok = (c0 >= -1) & (r0 >= -1) & (c0 < w) & (r0 < h)
        vals = np.zeros(np.shape(c))
        for dr, dc, wt in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
            rr, cc = np.clip(r0 + dr, 0, h - 1), np.clip(c0 + dc, 0, w - 1)
            vals = vals + wt * self.fix_rate[rr, cc]
        out[ok] = vals[ok]
        return out


@dataclass
class RouteReport:
    """A route's expected fixes and gaps (see module docstring)."""

    length_m: float
    photos: int
    expected_fixes: float
    worst_gap_s: float
    worst_gap_m: float
    worst_gap_at: tuple[tuple[float, float], tuple[float, float]] | None  # (lat, lon) where the worst gap starts, ends
    localizable_share: float  # of the route's photos, those with p >= LOCALIZABLE_P
    p_gap_exceeds: float  # probability that a run of misses outlasts max_gap_s (independent photos)
    meets_gap: bool = True

    def as_dict(self) -> dict[str, Any]:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


@dataclass
class Route:
    """A planned route: waypoints (lat, lon) and its report; ``photo_points`` (lat, lon, p) along it."""

    waypoints: list[tuple[float, float]]
    report: RouteReport
    weight: float
    photo_points: list[tuple[float, float, float]] = field(default_factory=list)


def gap_exceedance(p: np.ndarray, k: int) -> float:
    """The probability that ``k`` or more consecutive photos all miss, each fixing independently with ``p[i]``."""
    p = np.nan_to_num(np.asarray(p, float), nan=0.0)
    if k <= 0:
        return 1.0
    if len(p) < k:
        return 0.0
    state = np.zeros(k)  # state[j]: P(no run of k yet, and the current run of misses is j)
    state[0] = 1.0
    exceeded = 0.0
    for pi in p:
        new = np.zeros(k)
        new[0] = state.sum() * pi
        new[1:] = state[:-1] * (1 - pi)
        exceeded += state[-1] * (1 - pi)
        state = new
    return float(min(max(exceeded, 0.0), 1.0))


def evaluate(forecast: Forecast, xy: np.ndarray, *, speed_mps: float, interval_s: float, max_gap_s: float,
             to_wgs84: Any) -> tuple[RouteReport, list[tuple[float, float, float]]]:  # fmt: skip
    """Photos every ``speed * interval`` m along the polyline ``xy`` (map CRS): expected fixes and gaps."""
    seg = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
    length = float(seg.sum())
    step = speed_mps * interval_s
    n = max(int(length // step) + 1, 1)
    s = np.linspace(0.0, length, n) if n > 1 else np.zeros(1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    px = np.interp(s, cum, xy[:, 0]) if len(xy) > 1 else xy[:1, 0]
    py = np.interp(s, cum, xy[:, 1]) if len(xy) > 1 else xy[:1, 1]
    p = np.nan_to_num(forecast.sample(px, py), nan=0.0)
    good = np.flatnonzero(p >= LOCALIZABLE_P)
    marks = np.concatenate([[-1], good, [n]])  # the ends count as gaps' edges (no fix before the first photo)
    gaps = np.diff(marks) - 1  # photos without an expected fix between two with one
    worst = int(np.argmax(gaps)) if len(gaps) else 0
    worst_photos = int(gaps[worst]) if len(gaps) else 0
    worst_s = (worst_photos + 1) * interval_s if worst_photos else 0.0
    lon, lat = to_wgs84.transform(px, py)
    at = None
    if worst_photos:
        a, b = max(marks[worst], 0), min(marks[worst + 1], n - 1)
        at = ((float(lat[a]), float(lon[a])), (float(lat[b]), float(lon[b])))
    k = max(math.floor(max_gap_s / interval_s), 1)
    rep = RouteReport(length, n, float(p.sum()), worst_s, worst_s * speed_mps, at, float(len(good) / n),
                      gap_exceedance(p, k), worst_s <= max_gap_s)  # fmt: skip
    return rep, [(float(a), float(o), float(v)) for a, o, v in zip(lat, lon, p, strict=True)]


def _route(forecast: Forecast, xy: np.ndarray, weight: float, *, speed_mps: float, interval_s: float, max_gap_s: float,
           to_wgs84: Any) -> Route:  # fmt: skip
    """The polyline ``xy`` (map CRS) as a :class:`Route`, evaluated (:func:`evaluate`)."""
    rep, pts = evaluate(forecast, xy, speed_mps=speed_mps, interval_s=interval_s, max_gap_s=max_gap_s,
                        to_wgs84=to_wgs84)  # fmt: skip
    lon, lat = to_wgs84.transform(xy[:, 0], xy[:, 1])
    return Route([(float(la), float(lo)) for la, lo in zip(lat, lon, strict=True)], rep, weight, pts)


def _simplify(xy: np.ndarray, tolerance_m: float) -> np.ndarray:
    """Fewer waypoints: Douglas-Peucker (OpenCV's approxPolyDP) within ``tolerance_m``."""
    import cv2

    if len(xy) <= 2:
        return xy
    origin = xy[0].copy()  # float32 for OpenCV: relative coordinates keep the centimetres
    out = cv2.approxPolyDP((xy - origin).astype(np.float32).reshape(-1, 1, 2), tolerance_m, False)
    return out.reshape(-1, 2).astype(np.float64) + origin


def _clear(xy: np.ndarray, gx: np.ndarray, gy: np.ndarray, res: float, passable: np.ndarray) -> bool:
    """Whether the polyline ``xy`` stays on passable cells (sampled every half cell)."""
    for (x0, y0), (x1, y1) in itertools.pairwise(xy):
        n = max(int(math.hypot(x1 - x0, y1 - y0) / (res / 2)), 1) + 1
        xs, ys = np.linspace(x0, x1, n), np.linspace(y0, y1, n)
        c = np.clip(np.round((xs - gx[0]) / res).astype(int), 0, len(gx) - 1)
        r = np.clip(np.round((gy[0] - ys) / res).astype(int), 0, len(gy) - 1)
        if not passable[r, c].all():
            return False
    return True


def _near_polygons(x: np.ndarray, y: np.ndarray, polys: list[np.ndarray], margin: float) -> np.ndarray:
    """Whether each point (x, y) lies inside one of ``polys`` or within ``margin`` of its edges."""
    from matplotlib.path import Path as MplPath

    pts = np.column_stack([np.ravel(x), np.ravel(y)])
    hit = np.zeros(len(pts), bool)
    for poly in polys:
        hit |= MplPath(poly).contains_points(pts)
        if margin > 0:
            ring = np.vstack([poly, poly[:1]])
            for a, b in itertools.pairwise(ring):
                d = b - a
                t = np.clip(((pts - a) @ d) / max(float(d @ d), 1e-12), 0.0, 1.0)
                hit |= np.hypot(*(pts - a - t[:, None] * d).T) < margin
    return hit.reshape(np.shape(x))


def _clear_of(xy: np.ndarray, polys: list[np.ndarray] | None, step_m: float = 1.0) -> bool:
    """Whether the polyline ``xy`` keeps out of every polygon of ``polys`` (sampled every ``step_m``)."""
    if not polys:
        return True
    for (x0, y0), (x1, y1) in itertools.pairwise(xy):
        n = max(int(math.hypot(x1 - x0, y1 - y0) / step_m), 1) + 1
        if _near_polygons(np.linspace(x0, x1, n), np.linspace(y0, y1, n), polys, 0.0).any():
            return False
    return True


def _search_resolution(forecast: Forecast) -> float:
    """The search grid's cell: half the forecast's spacing, at most 25 m."""
    return min(forecast.spacing_m / 2.0, 25.0)


def _search_grid(forecast: Forecast, res: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres (x ascending, y descending) of a ``res`` grid over the forecast's extent."""
    h, w = forecast.fix_rate.shape
    x0, y0 = forecast.transform @ (0, 0)
    x1, y1 = forecast.transform @ (w, h)
    return np.arange(min(x0, x1) + res / 2, max(x0, x1), res), np.arange(max(y0, y1) - res / 2, min(y0, y1), -res)


def plan_transit(forecast: Forecast, start: tuple[float, float], goal: tuple[float, float], *, speed_mps: float = 10.0,
                 interval_s: float = 2.0, max_gap_s: float = 20.0, keep_out: list[np.ndarray] | None = None,
                 resolution_m: float | None = None) -> tuple[Route, Route]:  # fmt: skip
    """The planned route from ``start`` to ``goal`` (lat, lon) and the straight line, both evaluated."""
    from skimage.graph import MCP_Geometric

    if speed_mps <= 0 or interval_s <= 0 or max_gap_s <= 0:
        raise InvalidInputError("--speed, --interval and --max-gap-s must be positive")
    to_map, to_wgs = transformer(WGS84, forecast.crs), transformer(forecast.crs, WGS84)
    res = resolution_m or _search_resolution(forecast)
    gx, gy = _search_grid(forecast, res)
    mx, my = np.meshgrid(gx, gy)
    p = forecast.sample(mx, my)
    on_map = np.isfinite(p)
    passable = on_map.copy()
    if keep_out:  # a cell within one cell of a keep-out area is closed too: no move between open cells cuts it
        passable &= ~_near_polygons(mx, my, keep_out, res)

    def cell(latlon: tuple[float, float], what: str) -> tuple[int, int]:
        x, y = to_map.transform(latlon[1], latlon[0])
        c, r = round((x - gx[0]) / res), round((gy[0] - y) / res)
        if not (0 <= r < len(gy) and 0 <= c < len(gx)) or not on_map[r, c]:
            raise InvalidInputError(f"--{what} {latlon[0]:.6f},{latlon[1]:.6f} is off the forecast's map")
        if keep_out and _near_polygons(np.array([x]), np.array([y]), keep_out, 0.0)[0]:
            raise InvalidInputError(f"--{what} {latlon[0]:.6f},{latlon[1]:.6f} is in a keep-out area")
        passable[r, c] = True  # a start or goal beside a keep-out area
        return r, c

    a, b = cell(start, "from"), cell(goal, "to")
    sx, sy = to_map.transform(start[1], start[0])
    ex, ey = to_map.transform(goal[1], goal[0])
    straight_xy = np.array([[sx, sy], [ex, ey]], float)
    sr, spts = evaluate(forecast, straight_xy, speed_mps=speed_mps, interval_s=interval_s, max_gap_s=max_gap_s,
                        to_wgs84=to_wgs)  # fmt: skip
    straight = Route([start, goal], sr, 0.0, spts)  # the given points exactly, not their round trip through the CRS
    if sr.meets_gap and _clear(straight_xy, gx, gy, res, on_map) and _clear_of(straight_xy, keep_out):  # the shortest
        return straight, straight
    pz = np.nan_to_num(p, nan=0.0)

    def solve(weight: float) -> Route:
        costs = np.where(passable, 1.0 + weight * (1.0 - pz), np.inf)
        mcp = MCP_Geometric(costs, fully_connected=True)
        cum, _ = mcp.find_costs([a], [b])
        if not np.isfinite(cum[b]):
            raise InvalidInputError("no route joins --from and --to through the map outside the keep-out areas")
        path = np.array(mcp.traceback(b), float)
        xy = np.column_stack([gx[path[:, 1].astype(int)], gy[path[:, 0].astype(int)]])
        xy[0], xy[-1] = (sx, sy), (ex, ey)
        simple = _simplify(xy, res / 2)
        if not _clear_of(simple, keep_out):  # the simplified polyline cut a keep-out corner: keep every cell
            simple = xy
        return _route(forecast, simple, weight, speed_mps=speed_mps, interval_s=interval_s, max_gap_s=max_gap_s,
                      to_wgs84=to_wgs)  # fmt: skip

    best: Route | None = None
    for weight in WEIGHTS:
        route = solve(weight)
        if route.report.meets_gap:
            return route, straight
        if best is None or route.report.worst_gap_s < best.report.worst_gap_s:
            best = route
    assert best is not None
    best.report.meets_gap = False
    return best, straight


# -- writers ---------------------------------------------------------------------------------------------------


def write_qgc_plan(path: str | Path, route: Route, *, altitude_m: float, speed_mps: float,
                   keep_out: list[list[tuple[float, float]]] | None = None) -> Path:  # fmt: skip
    """A QGroundControl ``.plan``: take-off at the first waypoint, then MAV_CMD_NAV_WAYPOINT at each (relative
    altitude); keep-out areas as exclusion geofence polygons."""
    items: list[dict[str, Any]] = []
    for i, (lat, lon) in enumerate(route.waypoints):
        cmd = MAV_CMD_NAV_TAKEOFF if i == 0 else MAV_CMD_NAV_WAYPOINT
        items.append({
            "type": "SimpleItem", "autoContinue": True, "command": cmd, "doJumpId": i + 1,
            "frame": MAV_FRAME_GLOBAL_RELATIVE_ALT, "params": [0, 0, 0, None, lat, lon, altitude_m],
            "Altitude": altitude_m, "AltitudeMode": 1, "AMSLAltAboveTerrain": None,
        })  # fmt: skip
    home = route.waypoints[0]
    plan = {
        "fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
        "mission": {"version": 2, "firmwareType": 3, "vehicleType": 2, "cruiseSpeed": speed_mps,
                    "hoverSpeed": speed_mps, "plannedHomePosition": [home[0], home[1], 0], "items": items},
        "geoFence": {"version": 2, "circles": [], "polygons": [
            {"inclusion": False, "polygon": [[la, lo] for la, lo in poly], "version": 1} for poly in keep_out or []]},
        "rallyPoints": {"version": 2, "points": []},
    }  # fmt: skip
    with atomic_open(path, "w", encoding="utf-8") as fh:
        json.dump(plan, fh, indent=2)
    return Path(path)


def write_waypoints(path: str | Path, route: Route, *, altitude_m: float) -> Path:
    """QGC WPL 110 text: row 0 the home (frame 0, absolute), then take-off and the waypoints (relative alt)."""
    lines = ["QGC WPL 110"]
    home = route.waypoints[0]
    lines.append(f"0\t1\t0\t{MAV_CMD_NAV_WAYPOINT}\t0\t0\t0\t0\t{home[0]:.8f}\t{home[1]:.8f}\t0.000000\t1")
    for i, (lat, lon) in enumerate(route.waypoints, start=1):
        cmd = MAV_CMD_NAV_TAKEOFF if i == 1 else MAV_CMD_NAV_WAYPOINT
        lines.append(f"{i}\t0\t{MAV_FRAME_GLOBAL_RELATIVE_ALT}\t{cmd}\t0\t0\t0\t0\t{lat:.8f}\t{lon:.8f}\t"
                     f"{altitude_m:.6f}\t1")  # fmt: skip
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")
    return Path(path)


def write_route_geojson(path: str | Path, route: Route, straight: Route, straight_name: str = "straight") -> Path:
    """GeoJSON: the planned route and the straight line (or another route to compare with, ``straight_name``), with
    their reports, and the planned route's expected photo points with their forecast fix probability."""
    feats: list[dict[str, Any]] = []
    for name, r in (("planned", route), (straight_name, straight)):
        feats.append({"type": "Feature", "properties": {"route": name, **r.report.as_dict()},
                      "geometry": {"type": "LineString", "coordinates": [[lo, la] for la, lo in r.waypoints]}})
    for i, (la, lo, pr) in enumerate(route.photo_points):
        props = {"route": "planned", "photo": i, "fix_probability": round(pr, 3)}
        feats.append({"type": "Feature", "properties": props, "geometry": {"type": "Point", "coordinates": [lo, la]}})
    with atomic_open(path, "w", encoding="utf-8") as fh:
        json.dump({"type": "FeatureCollection", "features": feats}, fh)
    return Path(path)


def plot_route(path: str | Path, forecast: Forecast, route: Route, straight: Route, max_gap_s: float,
               straight_name: str = "straight") -> Path:  # fmt: skip
    """The heat map of the forecast's fix rate with the planned route and the straight line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = forecast.fix_rate.shape
    x0, y0 = forecast.transform @ (0, 0)
    x1, y1 = forecast.transform @ (w, h)
    to_map = transformer(WGS84, forecast.crs)
    fig, ax = plt.subplots(figsize=(8, 6))
    im = ax.imshow(np.ma.masked_invalid(forecast.fix_rate), extent=(x0, x1, y1, y0), cmap="RdYlGn", vmin=0, vmax=1)
    fig.colorbar(im, ax=ax, label="forecast fix rate")
    for r, style, name in ((straight, "k--", straight_name), (route, "b-", "planned")):
        xs, ys = to_map.transform([lo for _, lo in r.waypoints], [la for la, _ in r.waypoints])
        rep = r.report
        ax.plot(xs, ys, style, lw=2, label=f"{name}: {rep.length_m:.0f} m, worst gap {rep.worst_gap_s:.0f} s, "
                                           f"{rep.expected_fixes:.0f} fixes expected")  # fmt: skip
    ax.set_title(f"wildnav plan (max gap {max_gap_s:g} s)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="lower left", fontsize=8)
    ax.set_aspect("equal")
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return Path(path)


def _polygon_rings(path: str | Path, option: str) -> list[list[tuple[float, float]]]:
    """The outer rings, as (lat, lon), of every Polygon and MultiPolygon in a GeoJSON file (a geometry, a Feature or
    a FeatureCollection)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise InvalidInputError(f"{option} {path}: not a readable GeoJSON file: {exc}") from exc
    geoms = [f.get("geometry", {}) for f in data.get("features", [])] if data.get("type") == "FeatureCollection" \
        else [data.get("geometry", data)]  # fmt: skip
    rings = []
    for g in geoms:
        polys = [g["coordinates"]] if g.get("type") == "Polygon" else g.get("coordinates", []) \
            if g.get("type") == "MultiPolygon" else []  # fmt: skip
        rings.extend([(float(c[1]), float(c[0])) for c in poly[0]] for poly in polys)
    if not rings:
        raise InvalidInputError(f"{option} {path}: no Polygon or MultiPolygon in it")
    return rings


def read_keep_out(path: str | Path, crs: CRS) -> tuple[list[np.ndarray], list[list[tuple[float, float]]]]:
    """Keep-out polygons of a GeoJSON file: in the map's CRS (for the search) and as (lat, lon) rings."""
    rings_ll = _polygon_rings(path, "--keep-out")
    to_map = transformer(WGS84, crs)
    rings_xy = [np.column_stack(to_map.transform([lo for _, lo in r], [la for la, _ in r])) for r in rings_ll]
    return rings_xy, rings_ll


# -- surveys ---------------------------------------------------------------------------------------------------

SURVEY_ANGLES_DEG = tuple(range(0, 180, 15))  # line directions tried (clockwise from north)


def _sweep_lines(ring: np.ndarray, spacing_m: float, angle_deg: float) -> list[np.ndarray]:
    """Lawn-mower lines across the polygon ``ring`` (map CRS), ``spacing_m`` apart, along ``angle_deg`` (from
    north, clockwise), joined end to end (boustrophedon); each line is its inside stretches, in order."""
    a = math.radians(angle_deg)
    along = np.array([math.sin(a), math.cos(a)])  # unit vector of the lines (east, north)
    across = np.array([along[1], -along[0]])
    u, v = ring @ along, ring @ across
    lines: list[np.ndarray] = []
    for k, c in enumerate(np.arange(v.min() + spacing_m / 2, v.max(), spacing_m)):
        xs = []  # where the line v = c crosses the ring's edges (in u)
        for i in range(len(ring) - 1):
            v0, v1 = v[i], v[i + 1]
            if (v0 <= c < v1) or (v1 <= c < v0):
                xs.append(u[i] + (c - v0) / (v1 - v0) * (u[i + 1] - u[i]))
        xs.sort()
        if len(xs) < 2:
            continue
        pts = [along * x + across * c for x in xs[: len(xs) // 2 * 2]]  # in, out, in, out ...
        seg = np.array(pts if k % 2 == 0 else pts[::-1])
        lines.append(seg)
    return lines


def plan_survey(forecast: Forecast, area_ll: list[tuple[float, float]], *, spacing_m: float, speed_mps: float = 10.0,
                interval_s: float = 2.0, max_gap_s: float = 20.0,
                keep_out: list[np.ndarray] | None = None) -> tuple[Route, list[dict[str, Any]]]:  # fmt: skip
    """A lawn-mower survey of the polygon ``area_ll`` ((lat, lon) ring): the line direction of
    :data:`SURVEY_ANGLES_DEG` whose route has the smallest worst gap (then the most expected fixes, then the
    shortest); returns it and every direction's report. ``keep_out`` polygons (map CRS) are cut out of the lines
    (with a margin of one search cell) and flown round by the shortest path (:class:`_Detours`)."""
    if spacing_m <= 0:
        raise InvalidInputError(f"--spacing must be positive, got {spacing_m:g}")
    if len(area_ll) < 3:
        raise InvalidInputError("--area needs a polygon of at least 3 corners")
    ring = _area_ring(forecast, area_ll)
    if not np.isfinite(forecast.sample(ring[:, 0], ring[:, 1])).any():
        raise InvalidInputError("--area lies off the forecast's map")
    detours = _Detours(forecast, keep_out) if keep_out else None
    best: tuple[tuple[float, float, float], Route] | None = None
    table = []
    for angle in SURVEY_ANGLES_DEG:
        route = _survey_route(forecast, ring, float(angle), spacing_m, speed_mps, interval_s, max_gap_s, detours)
        rep = route.report
        table.append({"angle_deg": angle, **rep.as_dict()})
        key = (rep.worst_gap_s, -rep.expected_fixes, rep.length_m)
        if best is None or key < best[0]:
            best = (key, route)
    assert best is not None
    return best[1], table


def read_area(path: str | Path) -> list[tuple[float, float]]:
    """The first polygon of a GeoJSON file as a (lat, lon) ring."""
    return _polygon_rings(path, "--area")[0]


def plan_survey_direction(forecast: Forecast, area_ll: list[tuple[float, float]], angle_deg: float, spacing_m: float,
                          speed_mps: float, interval_s: float, max_gap_s: float,
                          keep_out: list[np.ndarray] | None = None) -> Route:  # fmt: skip
    """The survey with its lines along ``angle_deg`` (to compare the chosen direction with)."""
    ring = _area_ring(forecast, area_ll)
    detours = _Detours(forecast, keep_out) if keep_out else None
    return _survey_route(forecast, ring, angle_deg, spacing_m, speed_mps, interval_s, max_gap_s, detours)


def _area_ring(forecast: Forecast, area_ll: list[tuple[float, float]]) -> np.ndarray:
    """A (lat, lon) polygon in the forecast's CRS, closed."""
    xs, ys = transformer(WGS84, forecast.crs).transform([p[1] for p in area_ll], [p[0] for p in area_ll])
    ring = np.column_stack([xs, ys])
    return ring if np.allclose(ring[0], ring[-1]) else np.vstack([ring, ring[:1]])


class _Detours:
    """Shortest paths round keep-out areas (``MCP_Geometric`` on the search grid, cost 1 per metre; cells within one
    cell of a keep-out area closed), for the joins of a survey that would cross one."""

    def __init__(self, forecast: Forecast, keep_out: list[np.ndarray]) -> None:
        self.keep_out, self.res = keep_out, _search_resolution(forecast)
        self.gx, self.gy = _search_grid(forecast, self.res)
        mx, my = np.meshgrid(self.gx, self.gy)
        self.open = ~_near_polygons(mx, my, keep_out, self.res)

    def clip(self, a: np.ndarray, b: np.ndarray) -> list[np.ndarray]:
        """The stretches of the segment ``a``-``b`` farther than 1.5 cells from every keep-out area (sampled every
        metre), as (2, 2) arrays in the segment's direction."""
        n = max(int(math.hypot(*(b - a))), 1) + 1
        t = np.linspace(0.0, 1.0, n)
        pts = a + t[:, None] * (b - a)
        ok = ~_near_polygons(pts[:, 0], pts[:, 1], self.keep_out, 1.5 * self.res)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
        return [np.array([pts[i], pts[j - 1]]) for i, j in zip(edges[::2], edges[1::2], strict=True) if j - 1 > i]

    def join(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """A polyline from ``a`` to ``b`` that keeps out of the keep-out areas (the segment itself when it does)."""
        seg = np.array([a, b])
        if _clear_of(seg, self.keep_out):
            return seg
        from skimage.graph import MCP_Geometric

        def cell(p: np.ndarray) -> tuple[int, int]:
            c = int(np.clip(round((p[0] - self.gx[0]) / self.res), 0, len(self.gx) - 1))
            return int(np.clip(round((self.gy[0] - p[1]) / self.res), 0, len(self.gy) - 1)), c

        ca, cb = cell(a), cell(b)
        passable = self.open.copy()
        passable[ca], passable[cb] = True, True
        mcp = MCP_Geometric(np.where(passable, 1.0, np.inf), fully_connected=True)
        cum, _ = mcp.find_costs([ca], [cb])
        if not np.isfinite(cum[cb]):
            raise InvalidInputError("a survey line cannot be reached round the keep-out areas")
        path = np.array(mcp.traceback(cb), int)
        xy = np.vstack([a, np.column_stack([self.gx[path[:, 1]], self.gy[path[:, 0]]])[1:-1], b])
        simple = _simplify(xy, self.res / 2)
        return simple if _clear_of(simple, self.keep_out) else xy


def _survey_route(forecast: Forecast, ring: np.ndarray, angle_deg: float, spacing_m: float, speed_mps: float,
                  interval_s: float, max_gap_s: float, detours: _Detours | None = None) -> Route:  # fmt: skip
    lines = _sweep_lines(ring, spacing_m, angle_deg)
    if not lines:
        raise InvalidInputError(f"--area is narrower than one --spacing ({spacing_m:g} m)")
    xy = np.vstack(lines)
    if detours is not None:
        stretches = [s for line in lines for a, b in zip(line[::2], line[1::2], strict=True)
                     for s in detours.clip(a, b)]  # fmt: skip
        if not stretches:
            raise InvalidInputError("--keep-out covers the whole --area")
        parts = [stretches[0]]
        for prev, nxt in itertools.pairwise(stretches):
            parts += [detours.join(prev[-1], nxt[0])[1:-1], nxt]
        xy = np.vstack([p for p in parts if len(p)])
    return _route(forecast, xy, angle_deg, speed_mps=speed_mps, interval_s=interval_s,
                  max_gap_s=max_gap_s, to_wgs84=transformer(forecast.crs, WGS84))  # fmt: skip
