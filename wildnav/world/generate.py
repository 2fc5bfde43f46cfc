"""A seeded synthetic "wild" area as a georeferenced GeoTIFF, for offline demos, tests and benchmarks.

The scene imitates aerial imagery of the paper's area in south-west Finland at ~0.15 m/px: mixed
conifer/birch forest canopy (tree crowns with shadows), clearings, fields with furrows and tramlines,
gravel roads, a shoreline with featureless water, and a few buildings with gabled roofs.

Every pixel is a pure function of its global position and the seed, so the raster is written block by
block (tiled, compressed GeoTIFF with overviews) and never held in memory whole; any block can be
regenerated independently and the result does not depend on the block size.
"""


from __future__ import annotations

import logging
import math
from pathlib import Path

import cv2
import numpy as np
import rasterio
from affine import Affine
from pyproj import CRS
from rasterio.enums import Resampling
from rasterio.windows import Window

from wildnav.atomic import atomic_path
from wildnav.errors import InvalidInputError
from wildnav.geo import from_lonlat, utm_crs_for
from wildnav.world.layout import (
    BLOCK,
    COARSE,
    DEFAULT_CRS,
    DEFAULT_ORIGIN_LONLAT,
    LABEL_CLEARING,
    LABEL_FOREST,
    MARGIN,
    _fbm,
    _hash,
    _Layout,
    _plan_layout,
    _value_noise,
    _white,
)
from wildnav.world.state import LABEL_FELLED, Changes, WorldState, apply_changes

log = logging.getLogger(__name__)



# ---------------------------------------------------------------------------------------------------------
# Block renderer
# ---------------------------------------------------------------------------------------------------------


def _coarse_lookup(arr: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    cx = np.clip((x // COARSE).astype(np.int64), 0, arr.shape[1] - 1)
    cy = np.clip((y // COARSE).astype(np.int64), 0, arr.shape[0] - 1)
    return arr[cy, cx]


def _coarse_upsample(arr: np.ndarray, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """Bilinear upsampling of a coarse float map to the pixel grid of a block (seamless across blocks)."""
    xs = (x0 + np.arange(w) + 0.5) / COARSE - 0.5
    ys = (y0 + np.arange(h) + 0.5) / COARSE - 0.5
    mx, my = np.meshgrid(xs.astype(np.float32), ys.astype(np.float32))
    return cv2.remap(arr.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _poly_px(poly: np.ndarray, x0: int, y0: int) -> np.ndarray:
    return np.round((poly - [x0, y0]) * 16).astype(np.int32)


SNOW = np.array([232, 236, 242], np.float32)
# deciduous crowns by season (summer: the layout's own colours); autumn draws one of three per tree
AUTUMN_CROWNS = np.array([[196, 132, 40], [210, 176, 60], [168, 72, 40]], np.float32)


def _render_block(L: _Layout, x0: int, y0: int, w: int, h: int, state: WorldState | None = None) -> np.ndarray:
    """RGB uint8 pixels of the global window ``[x0, x0+w) x [y0, y0+h)`` in ``state`` (default: summer)."""
    st = state or WorldState()
    season = st.season
    sun = st.sun_vector()
    shadow_k = st.shadow_scale()
    m = 1.0 / L.gsd_m
    s = L.seed
    # Work on an enlarged window so every blur and crown is seamless at block edges.
    X0, Y0, W, H = x0 - MARGIN, y0 - MARGIN, w + 2 * MARGIN, h + 2 * MARGIN
    gx = (X0 + np.arange(W, dtype=np.float32))[None, :] + 0.5
    gy = (Y0 + np.arange(H, dtype=np.float32))[:, None] + 0.5
    fine = _white(X0, Y0, W, H, s + 1)
    n_mid = _fbm(X0, Y0, W, H, 6 * m, s + 2, 3)
    n_low = _fbm(X0, Y0, W, H, 40 * m, s + 3, 3)

    # Forest floor / clearing ground: moss, heather, grass.
    img = np.empty((H, W, 3), np.float32)
    base = np.array([70, 84, 48], np.float32)
    tint = np.array([34, 26, 10], np.float32)
    g = (0.75 + 0.5 * n_mid + 0.15 * (fine - 0.5))[..., None]
    if season == "autumn":
        base = np.array([84, 76, 42], np.float32)
    elif season == "spring":
        base = np.array([86, 80, 50], np.float32)
    img[:] = (base + tint * (n_low[..., None] - 0.5) * 2) * g
    if (L.coarse_label == LABEL_FELLED).any():  # felled stands: stumps and brown slash
        felled = _coarse_upsample((L.coarse_label == LABEL_FELLED).astype(np.float32), X0, Y0, W, H)[..., None]
        slash_n = _value_noise(X0, Y0, W, H, 0.8 * m, s + 41)[..., None]
        slash = np.array([112, 92, 64], np.float32) * (0.7 + 0.6 * slash_n)
        img = img * (1 - felled) + slash * felled
    if season == "winter":  # snow on the open ground (and under the trees)
        snow = SNOW * (0.94 + 0.06 * n_mid[..., None] + 0.04 * (fine[..., None] - 0.5))
        img = img * 0.1 + snow * 0.9

    # Fields with furrows and tramlines.
    def outside(poly: np.ndarray, pad: float = 0.0) -> bool:
        return bool(poly[:, 0].max() + pad < X0 or poly[:, 0].min() - pad > X0 + W
                    or poly[:, 1].max() + pad < Y0 or poly[:, 1].min() - pad > Y0 + H)

    for f in L.fields:
        if outside(f.polygon):
            continue
        mask = np.zeros((H, W), np.uint8)
        cv2.fillPoly(mask, [_poly_px(f.polygon, X0, Y0)], 1, lineType=cv2.LINE_AA, shift=4)
        if not mask.any():
            continue
        bx, by, bw, bh = cv2.boundingRect(mask)
        bx, by = max(bx - 2, 0), max(by - 2, 0)
        sl = (slice(by, by + bh + 4), slice(bx, bx + bw + 4))
        c, si = math.cos(f.angle), math.sin(f.angle)
        across = -gx[:, sl[1]] * si + gy[sl[0], :] * c
        stripes = (0.5 + 0.5 * np.sin(2 * np.pi * across / f.period_px + 3 * n_mid[sl]))[..., None]
        tram = (np.abs(((across / (18 * m)) % 1.0) - 0.5) < 0.35 / 18).astype(np.float32)[..., None]
        color, stripe = np.array(f.color, np.float32), np.array(f.stripe_color, np.float32)
        depth = 0.24
        if season == "autumn":  # ripe or harvested: gold and stubble
            color, stripe = np.array([196, 168, 96], np.float32), np.array([176, 146, 84], np.float32)
        elif season == "spring":  # ploughed: dark furrows
            color, stripe, depth = np.array([96, 74, 52], np.float32), np.array([74, 56, 40], np.float32), 0.45
        elif season == "winter":  # under snow, the furrows just show
            color, stripe, depth = SNOW, SNOW * 0.96, 0.06
        col = color * (1 - depth * stripes)
        col = col * 0.35 + stripe * 0.65 * (1 - 0.25 * stripes)
        col *= 0.85 + 0.3 * n_low[sl][..., None] + 0.12 * (fine[sl][..., None] - 0.5) - 0.25 * tram
        a = cv2.GaussianBlur(mask[sl].astype(np.float32), (3, 3), 0)[..., None]
        img[sl] = img[sl] * (1 - a) + col * a

    # Water with a sand/rock shore: smooth, almost featureless.
    sd = L.water_signed(gx, gy, _coarse_upsample(L.coarse_wobble, X0, Y0, W, H))
    shore_w = 3.0 * m
    if sd.max() > -2 * shore_w:
        sand = np.clip(1 - np.abs(sd + shore_w * 0.3) / shore_w, 0, 1)[..., None]
        grain = 0.8 + 0.35 * n_mid[..., None] + 0.2 * (fine[..., None] - 0.5)
        sand_col = np.array([150, 142, 120], np.float32) * grain
        img = img * (1 - sand) + sand_col * sand
        wet = np.clip(sd / (1.5 * m), 0, 1)[..., None]
        depth = np.clip(sd / (25 * m), 0, 1)[..., None]
        water_col = (np.array([58, 72, 70], np.float32) * (1 - depth) + np.array([26, 38, 46], np.float32) * depth)
        water_col = water_col * (0.97 + 0.06 * n_low[..., None])
        if season == "winter":  # ice with a little snow on it
            water_col = np.array([178, 186, 194], np.float32) * (0.96 + 0.08 * n_low[..., None])
        img = img * (1 - wet) + water_col * wet
        if np.abs(sd).min() < 5 * m:  # rocks along the shore
            rock_n = _value_noise(X0, Y0, W, H, 1.5 * m, s + 13)
            rocks = ((rock_n > 0.82) & (np.abs(sd) < 5 * m)).astype(np.float32)[..., None]
            img = img * (1 - rocks) + np.array([125, 122, 118], np.float32) * (0.7 + 0.5 * rock_n[..., None]) * rocks

    # Gravel roads with grass verges and wheel tracks.
    for r in L.roads:
        if outside(r, L.road_width_px * 2):
            continue
        pts = _poly_px(r, X0, Y0)
        for width_px, col, k in (
            (L.road_width_px + 3 * m, np.array([104, 120, 62], np.float32) if season != "winter" else SNOW, 0.6),
            (L.road_width_px, np.array([168, 158, 136], np.float32) if season != "winter"
             else np.array([214, 214, 216], np.float32), 1.0),
        ):
            mask = np.zeros((H, W), np.uint8)
            cv2.polylines(mask, [pts], False, 1, thickness=max(1, round(width_px)), lineType=cv2.LINE_AA, shift=4)
            if not mask.any():
                break
            a = cv2.GaussianBlur(mask.astype(np.float32), (5, 5), 0)[..., None] * k
            c2 = col * (0.85 + 0.25 * n_mid[..., None] + 0.3 * (fine[..., None] - 0.5))
            img = img * (1 - a) + c2 * a
        else:
            # wheel tracks: two darker lines offset from the centre line
            d = np.diff(r, axis=0)
            nrm = np.column_stack([-d[:, 1], d[:, 0]]) / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
            nrm = np.vstack([nrm, nrm[-1:]])
            mask = np.zeros((H, W), np.uint8)
            for sgn in (-1, 1):
                track = r + sgn * nrm * 0.85 * m
                cv2.polylines(mask, [_poly_px(track, X0, Y0)], False, 1, thickness=max(1, round(0.45 * m)),
                              lineType=cv2.LINE_AA, shift=4)
            a = cv2.GaussianBlur(mask.astype(np.float32), (3, 3), 0)[..., None] * 0.35
            img = img * (1 - a)

    # Trees on a jittered grid: shadows first, then layered crowns lit from the sun side.
    cell = 3.6 * m
    shadow = np.zeros((H, W), np.float32)
    crowns = np.zeros((H, W, 3), np.float32)
    crown_a = np.zeros((H, W), np.float32)
    ci0, ci1 = math.floor((X0 - 4 * m) / cell), math.ceil((X0 + W + 4 * m) / cell)
    cj0, cj1 = math.floor((Y0 - 4 * m) / cell), math.ceil((Y0 + H + 4 * m) / cell)
    ci, cj = np.meshgrid(np.arange(ci0, ci1), np.arange(cj0, cj1))
    ci, cj = ci.ravel(), cj.ravel()
    r0, r1, r2, r3, r4 = (_hash(ci, cj, s + 20 + k) for k in range(5))
    tx = (ci + 0.1 + 0.8 * r0) * cell
    ty = (cj + 0.1 + 0.8 * r1) * cell
    lab = _coarse_lookup(L.coarse_label, tx, ty)
    dens = _coarse_lookup(L.coarse_density, tx, ty)
    keep = ((lab == LABEL_FOREST) & (r2 < dens)) | ((lab == LABEL_CLEARING) & (r2 < 0.12))
    sdt = L.water_signed(tx, ty, _coarse_lookup(L.coarse_wobble, tx, ty))
    keep &= sdt < -4 * m
    shadow_vec = -sun / np.hypot(*sun)
    x, y, a_, b_ = tx[keep] - X0, ty[keep] - Y0, r3[keep], r4[keep]
    conifer = b_ < 0.62
    rad = np.where(conifer, (0.9 + 1.3 * a_) * m, (1.4 + 1.6 * a_) * m)
    leaf = np.array([84, 112, 52]) * (0.8 + 0.35 * b_)[:, None]
    if season == "autumn":
        leaf = AUTUMN_CROWNS[np.minimum((a_ * 3).astype(int), 2)] * (0.85 + 0.3 * b_)[:, None]
    elif season == "winter":  # leaf-off: a thin grey-brown tangle of branches
        leaf = np.array([112, 102, 92]) * (0.85 + 0.3 * b_)[:, None]
    elif season == "spring":  # fresh light green, not yet full
        leaf = np.array([124, 162, 82]) * (0.85 + 0.3 * b_)[:, None]
    base_c = np.where(conifer[:, None], np.array([34, 58, 34]) * (0.8 + 0.4 * a_)[:, None], leaf)
    # leaf-off deciduous crowns in winter let the snow through
    alphas = np.where(conifer, 1.0, 0.4 if season == "winter" else 1.0).tolist()
    shadow_ang = math.degrees(math.atan2(shadow_vec[1], shadow_vec[0]))
    reach = rad * 1.6 * shadow_k  # a tree's height is 1.6 crown radii: its shadow's reach
    sh_c = np.round(np.column_stack([x + shadow_vec[0] * reach, y + shadow_vec[1] * reach]) * 16).astype(int)
    sh_ax = np.round(np.column_stack([rad * (0.25 + shadow_k), rad]) * 16).astype(int)
    for k in range(len(x)):
        cv2.ellipse(shadow, tuple(sh_c[k].tolist()), tuple(sh_ax[k].tolist()), shadow_ang, 0, 360, 1.0, -1,
                    cv2.LINE_AA, 4)
    for level, (fr, br) in enumerate(((1.0, 0.62), (0.72, 0.9), (0.42, 1.2))):
        off = (1 - fr) * rad * 0.7
        centres = np.round(np.column_stack([x + sun[0] * off, y + sun[1] * off]) * 16).astype(int).tolist()
        radii = np.maximum(1, np.round(rad * fr * 16)).astype(int).tolist()
        cols = np.clip(base_c * br, 0, 255).tolist()
        for c_, r_, col, alpha in zip(centres, radii, cols, alphas, strict=True):
            cv2.circle(crowns, tuple(c_), r_, col, -1, cv2.LINE_AA, 4)
            if level == 0:
                cv2.circle(crown_a, tuple(c_), r_, alpha, -1, cv2.LINE_AA, 4)
    shadow = cv2.GaussianBlur(shadow, (0, 0), 0.25 * m)
    img *= (1 - 0.55 * np.clip(shadow, 0, 1))[..., None]
    crown_tex = (0.78 + 0.44 * _value_noise(X0, Y0, W, H, 0.35 * m, s + 30) + 0.12 * (fine - 0.5))[..., None]
    ca = np.clip(crown_a, 0, 1)[..., None]
    img = img * (1 - ca) + crowns * crown_tex * ca

    # Buildings: shadow, then a gabled roof (two halves lit differently) with a ridge line.
    for b in L.buildings:
        sh = b.polygon + shadow_vec * b.height_px * shadow_k
        hull = cv2.convexHull(np.vstack([b.polygon, sh]).astype(np.float32))[:, 0, :]
        if outside(hull, 4):
            continue
        bx0, by0 = max(int(hull[:, 0].min()) - X0 - 4, 0), max(int(hull[:, 1].min()) - Y0 - 4, 0)
        bx1, by1 = min(int(hull[:, 0].max()) - X0 + 5, W), min(int(hull[:, 1].max()) - Y0 + 5, H)
        sl = (slice(by0, by1), slice(bx0, bx1))
        ox, oy = X0 + bx0, Y0 + by0
        sw, shh = bx1 - bx0, by1 - by0
        mask = np.zeros((shh, sw), np.uint8)
        cv2.fillPoly(mask, [_poly_px(hull, ox, oy)], 1, lineType=cv2.LINE_AA, shift=4)
        sub = img[sl] * (1 - 0.5 * cv2.GaussianBlur(mask.astype(np.float32), (3, 3), 0))[..., None]
        p = b.polygon
        mid_a, mid_b = (p[0] + p[3]) / 2, (p[1] + p[2]) / 2
        for half, shade in (([p[0], p[1], mid_b, mid_a], 1.0), ([mid_a, mid_b, p[2], p[3]], 0.72)):
            mask = np.zeros((shh, sw), np.uint8)
            cv2.fillPoly(mask, [_poly_px(np.array(half), ox, oy)], 1, lineType=cv2.LINE_AA, shift=4)
            a = mask.astype(np.float32)[..., None]
            roof = np.array(b.roof, np.float32) if season != "winter" else SNOW * 0.98
            col = roof * shade * (0.95 + 0.1 * fine[sl][..., None])
            sub = sub * (1 - a) + col * a
        ridge = np.zeros((shh, sw), np.uint8)
        cv2.line(ridge, tuple(_poly_px(mid_a[None], ox, oy)[0]), tuple(_poly_px(mid_b[None], ox, oy)[0]), 1,
                 max(1, round(0.3 * m)), cv2.LINE_AA, 4)
        img[sl] = sub * (1 - 0.3 * ridge[..., None])

    # Atmosphere / sensor: a touch of blur and grain, then crop the margin.
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    img += (fine[..., None] - 0.5) * 6
    out = np.clip(img[MARGIN:MARGIN + h, MARGIN:MARGIN + w], 0, 255)
    return out.astype(np.uint8)


# ---------------------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------------------


def generate_world(
    path: str | Path,
    *,
    size_px: tuple[int, int] | int,
    gsd_m: float = 0.15,
    crs: str | CRS | None = DEFAULT_CRS,
    origin_lonlat: tuple[float, float] = DEFAULT_ORIGIN_LONLAT,
    seed: int = 0,
    overviews: bool = True,
    progress: bool = False,
    state: WorldState | None = None,
    lake_radius_m: float = 0.0,
) -> Path:
    """Write a synthetic wild-area RGB GeoTIFF of ``size_px`` = (width, height) pixels and return its path.

    ``origin_lonlat`` is the (lon, lat) of the world's centre; ``crs`` a projected CRS in metres (default
    ETRS-TM35FIN, EPSG:3067). The raster is generated block by block (512 px, deflate, tiled) with average
    overviews, written atomically. Same arguments -> same pixels. ``state`` renders the same area in another
    season, sun or with changed ground (:mod:`wildnav.world.state`); a changed world also gets
    ``NAME.changes.tif`` beside it: the changed cells (1) at the layout's resolution (8 world pixels).
    ``lake_radius_m`` > 0 puts a round lake (wobbly shore) of that radius at the centre instead of the shoreline in
    a corner, e.g. water between two points to plan round (``bench/bench_plan.py``); 0, the default, leaves every
    byte as it was.
    """
    width, height = (size_px, size_px) if isinstance(size_px, int) else (int(size_px[0]), int(size_px[1]))
    if width < 64 or height < 64:
        raise InvalidInputError(f"world size must be at least 64x64 px, got {width}x{height}")
    if not 0.01 <= gsd_m <= 10:
        raise InvalidInputError(f"world GSD must be in [0.01, 10] m/px, got {gsd_m}")
    if not 0 <= lake_radius_m < min(width, height) * gsd_m / 2:
        raise InvalidInputError(f"lake radius must be in [0, {min(width, height) * gsd_m / 2:g}) m (half the "
                                f"world's short side), got {lake_radius_m:g}")
    crs_obj = CRS.from_user_input(crs) if crs is not None else None
    if crs_obj is None:

        crs_obj = utm_crs_for(*origin_lonlat)
    if not crs_obj.is_projected:
        raise InvalidInputError(f"world CRS must be projected (metres), got {crs_obj.name}")
    cx, cy = from_lonlat(crs_obj, origin_lonlat[0], origin_lonlat[1])
    transform = Affine(gsd_m, 0, float(cx) - width * gsd_m / 2, 0, -gsd_m, float(cy) + height * gsd_m / 2)
    state = state or WorldState()
    layout, changes = apply_changes(_plan_layout(width, height, gsd_m, seed, lake_radius_m), state)
    path = Path(path)
    profile = {
        "driver": "GTiff", "width": width, "height": height, "count": 3, "dtype": "uint8", "crs": crs_obj,
        "transform": transform, "tiled": True, "blockxsize": BLOCK, "blockysize": BLOCK, "compress": "deflate",
        "predictor": 2, "photometric": "RGB", "interleave": "pixel", "BIGTIFF": "IF_SAFER",
    }
    step = 2 * BLOCK  # generate 2x2 GeoTIFF blocks at a time (less margin overhead)
    blocks = [(x, y) for y in range(0, height, step) for x in range(0, width, step)]
    it = blocks
    if progress:
        from tqdm import tqdm

        it = tqdm(blocks, desc="world", unit="block")
    with atomic_path(path) as tmp:
        with rasterio.open(tmp, "w", **profile) as dst:
            dst.update_tags(SOFTWARE="wildnav.world", SEED=str(seed), ORIGIN_LONLAT=f"{origin_lonlat}")
            if lake_radius_m > 0:
                dst.update_tags(LAKE_RADIUS_M=f"{lake_radius_m:g}")
            if not state.is_default:
                dst.update_tags(**state.tags(), CHANGED_SHARE=f"{changes.share:.4f}")
            for x, y in it:
                w, h = min(step, width - x), min(step, height - y)
                block = _render_block(layout, x, y, w, h, state)
                dst.write(np.moveaxis(block, -1, 0), window=Window(x, y, w, h))
        if overviews:
            factors = [f for f in (2, 4, 8, 16, 32) if min(width, height) // f >= 64]
            if factors:
                with rasterio.open(tmp, "r+") as dst:
                    dst.build_overviews(factors, Resampling.average)
    if state.change > 0:
        write_change_mask(changes_path(path), changes, transform, crs_obj)
    log.info("wrote synthetic world %s (%dx%d px, %.2f m/px, %s)", path, width, height, gsd_m, crs_obj.to_string())
    return path


def changes_path(world: str | Path) -> Path:
    """Where a changed world's change mask is written: ``NAME.changes.tif`` beside ``NAME.tif``."""
    world = Path(world)
    return world.with_name(world.stem + ".changes.tif")


def write_change_mask(path: Path, changes: Changes, world_transform: Affine, crs: CRS) -> Path:
    """The changed cells (uint8 1, else 0) as a GeoTIFF at the layout's resolution (COARSE world pixels)."""
    t = world_transform @ Affine.scale(COARSE)
    mask = changes.mask.astype(np.uint8)
    profile = {"driver": "GTiff", "width": mask.shape[1], "height": mask.shape[0], "count": 1, "dtype": "uint8",
               "crs": crs, "transform": t, "compress": "deflate"}  # fmt: skip
    with atomic_path(path) as tmp, rasterio.open(tmp, "w", **profile) as dst:
        dst.write(mask[None])
        dst.update_tags(FELLED_CELLS=str(changes.felled_cells), NEW_BUILDINGS=str(changes.new_buildings),
                        REROUTED_ROADS=str(changes.rerouted_roads), CHANGED_SHARE=f"{changes.share:.4f}")
    return path


def render_preview(path: str | Path, out_png: str | Path, max_size: int = 1200) -> Path:
    """A downsampled PNG of a raster (reads an overview), for looking at a world."""
    with rasterio.open(path) as src:
        f = max(1.0, max(src.width, src.height) / max_size)
        arr = src.read([1, 2, 3], out_shape=(3, round(src.height / f), round(src.width / f)),
                       resampling=Resampling.average)
    cv2.imwrite(str(out_png), cv2.cvtColor(np.moveaxis(arr, 0, -1), cv2.COLOR_RGB2BGR))
    return Path(out_png)
