"""The world's layout and noise: land-cover fields, roads, water and buildings planned from the seed, and the
hash-based noise every pixel is drawn from (global coordinates, seed-deterministic)."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

log = logging.getLogger(__name__)

DEFAULT_CRS = "EPSG:3067"  # ETRS89 / TM35FIN: the UTM zone 35 grid Finnish orthophotos use
DEFAULT_ORIGIN_LONLAT = (22.30, 60.40)  # near Turku, the paper's flights
BLOCK = 512  # GeoTIFF block and generation block size (px)
COARSE = 8  # land-cover layout resolution: one coarse cell per COARSE x COARSE pixels
MARGIN = 48  # extra pixels generated around a block so blurs and crowns cross block edges seamlessly
SUN = np.array([-0.6, -0.8])  # shadows fall away from the sun, towards +x / +y in pixels (sun in the north-west... )


# ---------------------------------------------------------------------------------------------------------
# Hash-based noise (global-coordinate, seed-deterministic)
# ---------------------------------------------------------------------------------------------------------


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Uniform [0, 1) float32 from integer lattice coordinates (vectorised integer mixing)."""
    h = (np.asarray(ix, np.int64).astype(np.uint32) * np.uint32(374761393)) ^ (
        np.asarray(iy, np.int64).astype(np.uint32) * np.uint32(668265263)
    )
    h = h + np.uint32((seed * 2654435761) & 0xFFFFFFFF)
    h = (h ^ (h >> np.uint32(13))) * np.uint32(1274126177)
    h = h ^ (h >> np.uint32(16))
    h = h * np.uint32(2246822519)
    h = h ^ (h >> np.uint32(15))
    return (h >> np.uint32(8)).astype(np.float32) / np.float32(1 << 24)


def _value_noise(x0: int, y0: int, w: int, h: int, scale: float, seed: int, step: int = 1) -> np.ndarray:
    """Smooth value noise in [0, 1) on the pixel grid ``x0 + step*i``, ``y0 + step*j``; lattice spacing ``scale`` px."""
    xs = (x0 + step * np.arange(w, dtype=np.float64)) / scale
    ys = (y0 + step * np.arange(h, dtype=np.float64)) / scale
    ix0, iy0 = math.floor(xs[0]), math.floor(ys[0])
    ixs, iys = np.floor(xs).astype(np.int64) - ix0, np.floor(ys).astype(np.int64) - iy0
    lx, ly = int(ixs[-1]) + 2, int(iys[-1]) + 2
    gx, gy = np.meshgrid(np.arange(ix0, ix0 + lx), np.arange(iy0, iy0 + ly))
    lattice = _hash(gx, gy, seed)
    fx = (xs - np.floor(xs)).astype(np.float32)
    fy = (ys - np.floor(ys)).astype(np.float32)
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    rows = lattice[iys] * (1 - fy)[:, None] + lattice[iys + 1] * fy[:, None]  # (h, lx)
    return rows[:, ixs] * (1 - fx)[None, :] + rows[:, ixs + 1] * fx[None, :]


def _fbm(x0: int, y0: int, w: int, h: int, scale: float, seed: int, octaves: int = 4, step: int = 1) -> np.ndarray:
    """Fractal value noise, roughly in [0, 1)."""
    out = np.zeros((h, w), np.float32)
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        out += amp * _value_noise(x0, y0, w, h, scale / 2**o, seed + 101 * o, step)
        norm += amp
        amp *= 0.5
    return out / norm


def _white(x0: int, y0: int, w: int, h: int, seed: int) -> np.ndarray:
    """Per-pixel white noise in [0, 1)."""
    gx, gy = np.meshgrid(np.arange(x0, x0 + w), np.arange(y0, y0 + h))
    return _hash(gx, gy, seed)


# ---------------------------------------------------------------------------------------------------------
# Scene layout (vector features in global pixel coordinates, decided once from the seed)
# ---------------------------------------------------------------------------------------------------------


@dataclass
class _Field:
    polygon: np.ndarray  # (4, 2) px
    angle: float  # furrow direction (radians)
    period_px: float
    color: tuple[float, float, float]
    stripe_color: tuple[float, float, float]


@dataclass
class _Building:
    polygon: np.ndarray  # (4, 2) px, long axis first edge
    roof: tuple[float, float, float]
    height_px: float


@dataclass
class _Layout:
    width: int
    height: int
    gsd_m: float
    seed: int
    shore_angle: float
    shore_offset: float
    fields: list[_Field]
    roads: list[np.ndarray]  # polylines (N, 2) px
    road_width_px: float
    buildings: list[_Building]
    coarse_label: np.ndarray  # uint8 per coarse cell: 0 forest, 1 water, 2 field, 3 road/yard, 4 clearing
    coarse_density: np.ndarray  # float32 tree density 0..1
    coarse_wobble: np.ndarray  # float32 shoreline displacement (px) per coarse cell
    lake: tuple[float, float, float] | None = None  # (cx, cy, radius) px: a round lake instead of the shoreline

    def water_signed(self, x: np.ndarray, y: np.ndarray, wobble: np.ndarray) -> np.ndarray:
        """Positive on the water side of the shore (px), for the shoreline or the lake."""
        return _water_signed(self.shore_angle, self.shore_offset, x, y, wobble, self.lake)


LABEL_FOREST, LABEL_WATER, LABEL_FIELD, LABEL_ROAD, LABEL_CLEARING = 0, 1, 2, 3, 4


def _rect(cx: float, cy: float, w: float, h: float, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    pts = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    return pts @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])


def _water_signed(layout_angle: float, offset: float, x: np.ndarray, y: np.ndarray, wobble: np.ndarray,
                  lake: tuple[float, float, float] | None = None) -> np.ndarray:  # fmt: skip
    """Positive on the water side of the shoreline (or inside the round ``lake`` (cx, cy, radius) px)."""
    if lake is not None:
        return lake[2] - np.hypot(x - lake[0], y - lake[1]) + wobble
    return x * math.cos(layout_angle) + y * math.sin(layout_angle) - offset + wobble


def _plan_layout(width: int, height: int, gsd_m: float, seed: int, lake_radius_m: float = 0.0) -> _Layout:
    """The layout of a world; ``lake_radius_m`` > 0: a round lake of that radius at the centre instead of the
    shoreline in a corner (the same draws from the seed, so land features elsewhere stay where they were)."""
    rng = np.random.default_rng(seed)
    m = 1.0 / gsd_m  # pixels per metre
    cw, ch = math.ceil(width / COARSE), math.ceil(height / COARSE)
    diag = math.hypot(width, height)
    # Shoreline: water fills one corner, ~15 % of the area.
    shore_angle = rng.uniform(0, 2 * math.pi)
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], float)
    proj = corners @ np.array([math.cos(shore_angle), math.sin(shore_angle)])
    shore_offset = proj.max() - 0.32 * (proj.max() - proj.min())
    xs = (np.arange(cw) + 0.5) * COARSE
    ys = (np.arange(ch) + 0.5) * COARSE
    gx, gy = np.meshgrid(xs, ys)
    wobble = (_fbm(COARSE // 2, COARSE // 2, cw, ch, 220 * m, seed + 7, 4, COARSE) - 0.5) * 90 * m
    lake = (width / 2, height / 2, lake_radius_m * m) if lake_radius_m > 0 else None
    water = _water_signed(shore_angle, shore_offset, gx, gy, wobble, lake) > 0
    label = np.full((ch, cw), LABEL_FOREST, np.uint8)
    label[water] = LABEL_WATER
    density = 0.45 + 0.9 * _fbm(COARSE // 2, COARSE // 2, cw, ch, 90 * m, seed + 11, 3, COARSE)
    density = np.clip(density, 0, 1).astype(np.float32)
    clearing = density < 0.6
    label[clearing & ~water] = LABEL_CLEARING

    def land_at(p: np.ndarray) -> bool:
        cx, cy = int(p[0] // COARSE), int(p[1] // COARSE)
        return 0 <= cx < cw and 0 <= cy < ch and not water[cy, cx]

    # Fields: a few large rotated rectangles on land.
    fields: list[_Field] = []
    palette = [
        ((112, 88, 62), (92, 70, 50)),  # ploughed soil
        ((128, 140, 70), (100, 118, 58)),  # young crop
        ((176, 160, 100), (150, 134, 84)),  # stubble
        ((96, 124, 60), (82, 106, 52)),  # pasture
    ]
    n_fields = max(1, round(width * height * gsd_m**2 / 60000))
    for _ in range(60):
        if len(fields) >= n_fields:
            break
        fw, fh = rng.uniform(70, 160) * m, rng.uniform(50, 110) * m
        c = rng.uniform([0.1 * width, 0.1 * height], [0.9 * width, 0.9 * height])
        ang = rng.uniform(-0.5, 0.5)
        poly = _rect(c[0], c[1], fw, fh, ang)
        if not all(land_at(p) for p in [*poly, c]):
            continue
        if any(cv2.pointPolygonTest(f.polygon.astype(np.float32), (float(c[0]), float(c[1])), True) > -60 * m
               for f in fields):
            continue
        col, stripe = palette[int(rng.integers(len(palette)))]
        fields.append(_Field(poly, ang + rng.choice([0.0, math.pi / 2]), rng.uniform(1.2, 2.6) * m, col, stripe))
    field_mask = np.zeros((ch, cw), np.uint8)
    for f in fields:
        cv2.fillPoly(field_mask, [np.round(f.polygon / COARSE * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    label[(field_mask > 0) & ~water] = LABEL_FIELD

    # Roads: smooth random curves crossing the area, clipped where they meet the water.
    roads: list[np.ndarray] = []
    n_roads = 2 + int(diag * gsd_m > 900)
    for k in range(n_roads):
        start_side = (k + int(rng.integers(4))) % 4
        p = {0: [rng.uniform(0, width), -20.0], 1: [width + 20.0, rng.uniform(0, height)],
             2: [rng.uniform(0, width), height + 20.0], 3: [-20.0, rng.uniform(0, height)]}[start_side]
        p = np.array(p)
        heading = math.atan2(height / 2 - p[1], width / 2 - p[0]) + rng.uniform(-0.6, 0.6)
        pts = [p.copy()]
        step = 8 * m
        turn = 0.0
        for _ in range(int(2 * diag / step)):
            turn = 0.85 * turn + rng.normal(0, 0.035)
            heading += turn
            p = p + step * np.array([math.cos(heading), math.sin(heading)])
            if not land_at(p) and 0 <= p[0] < width and 0 <= p[1] < height:
                break
            pts.append(p.copy())
            if not (-40 <= p[0] <= width + 40 and -40 <= p[1] <= height + 40):
                break
        if len(pts) > 3:
            roads.append(np.array(pts))
    road_width_px = 4.5 * m
    road_mask = np.zeros((ch, cw), np.uint8)
    for r in roads:
        cv2.polylines(road_mask, [np.round(r / COARSE * 16).astype(np.int32)], False, 1,
                      thickness=max(1, round((road_width_px + 6 * m) / COARSE)), shift=4)
    label[road_mask > 0] = LABEL_ROAD

    # Buildings: beside the roads, aligned with them, with a yard.
    buildings: list[_Building] = []
    roofs = [(150, 62, 48), (120, 52, 44), (88, 90, 94), (60, 62, 66), (140, 120, 100)]
    n_build = max(2, round(width * height * gsd_m**2 / 25000))
    for _ in range(n_build * 10):
        if len(buildings) >= n_build or not roads:
            break
        r = roads[int(rng.integers(len(roads)))]
        i = int(rng.integers(1, len(r) - 1))
        d = r[i + 1] - r[i - 1]
        ang = math.atan2(d[1], d[0])
        side = rng.choice([-1.0, 1.0])
        bw, bh = rng.uniform(9, 18) * m, rng.uniform(6, 10) * m
        normal = np.array([-math.sin(ang), math.cos(ang)])
        c = r[i] + side * normal * (road_width_px / 2 + rng.uniform(8, 16) * m + bh / 2)
        if not (0.02 * width < c[0] < 0.98 * width and 0.02 * height < c[1] < 0.98 * height) or not land_at(c):
            continue
        if any(np.hypot(*(c - b.polygon.mean(0))) < 25 * m for b in buildings):
            continue
        if any(cv2.pointPolygonTest(f.polygon.astype(np.float32), (float(c[0]), float(c[1])), True) > -10 * m
               for f in fields):
            continue
        buildings.append(_Building(_rect(c[0], c[1], bw, bh, ang), roofs[int(rng.integers(len(roofs)))],
                                   rng.uniform(4, 8) * m))
    for b in buildings:
        yard = _rect(*b.polygon.mean(0), np.hypot(*(b.polygon[1] - b.polygon[0])) + 14 * m,
                     np.hypot(*(b.polygon[2] - b.polygon[1])) + 14 * m,
                     math.atan2(*(b.polygon[1] - b.polygon[0])[::-1]))
        cv2.fillPoly(label, [np.round(yard / COARSE * 16).astype(np.int32)], LABEL_ROAD, shift=4)
    return _Layout(width, height, gsd_m, seed, shore_angle, shore_offset, fields, roads, road_width_px, buildings,
                   label, density, wobble.astype(np.float32), lake)
