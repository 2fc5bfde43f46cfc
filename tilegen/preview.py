"""``tilegen preview``: a PNG overview of a map with tile outlines (reads decimated tiles, bounded memory)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import rasterio
from PIL import Image, ImageDraw
from rasterio.enums import Resampling

from wildnav.atomic import atomic_path
from wildnav.errors import InvalidInputError
from wildnav.mapformat import MapFolder, TileRecord, tile_id

OUTLINE = (255, 210, 0)
MISSING = (230, 40, 40)
BACKGROUND = (40, 40, 40)


def _extent(tiles: list[TileRecord]) -> tuple[float, float, float, float]:
    bs = [t.bounds() for t in tiles]
    return min(b[0] for b in bs), min(b[1] for b in bs), max(b[2] for b in bs), max(b[3] for b in bs)


def render_preview(root: str | Path, out: str | Path | None = None, *, max_px: int = 2000, labels: bool = True) -> Path:
    """Write the overview PNG (default ``<map>/preview.png``) and return its path."""
    if max_px < 64:
        raise InvalidInputError(f"--size must be at least 64 px, got {max_px}")
    folder = MapFolder(root)
    m = folder.load()
    if not m.tiles and not m.missing:
        raise InvalidInputError(f"{folder.root} has no tiles to preview")
    # planned-but-missing tiles are drawn from the grid description
    g = m.grid
    missing_recs: list[TileRecord] = []
    if m.missing and g.get("origin") and g.get("step_px"):
        ox, oy = g["origin"]
        sx, sy = g["step_px"]
        for tid in m.missing:
            try:
                row, col = int(tid[1:5]), int(tid[7:11])
            except ValueError:
                continue
            if tile_id(row, col) != tid:
                continue
            t = (m.gsd_m, 0.0, ox + col * sx * m.gsd_m, 0.0, -m.gsd_m, oy - row * sy * m.gsd_m)
            missing_recs.append(TileRecord(tid, "", row, col, m.tile_width, m.tile_height, t, {}, 0.0, ""))
    left, bottom, right, top = _extent(m.tiles + missing_recs)
    scale = max((right - left), (top - bottom)) / max_px  # metres per preview pixel
    scale = max(scale, m.gsd_m)
    width, height = max(1, math.ceil((right - left) / scale)), max(1, math.ceil((top - bottom) / scale))
    canvas = np.zeros((height, width, 3), np.uint8)
    canvas[...] = BACKGROUND
    # checkerboard where there is no data
    yy, xx = np.mgrid[0:height, 0:width]
    canvas[((yy // 8 + xx // 8) % 2).astype(bool)] = (60, 60, 60)
    for t in sorted(m.tiles, key=lambda r: (r.row, r.col)):
        b = t.bounds()
        c0, r0 = round((b[0] - left) / scale), round((top - b[3]) / scale)
        w = max(1, round((b[2] - b[0]) / scale))
        h = max(1, round((b[3] - b[1]) / scale))
        w, h = min(w, width - c0), min(h, height - r0)
        if w <= 0 or h <= 0:
            continue
        with rasterio.open(folder.tile_path(t)) as ds:
            rgb = ds.read([1, 2, 3], out_shape=(3, h, w), resampling=Resampling.average)
            mask = ds.dataset_mask(out_shape=(h, w), resampling=Resampling.nearest) > 0
        region = canvas[r0 : r0 + h, c0 : c0 + w]
        region[mask] = rgb.transpose(1, 2, 0)[mask]
    img = Image.fromarray(canvas)
    draw = ImageDraw.Draw(img)
    for t, colour in [(t, OUTLINE) for t in m.tiles] + [(t, MISSING) for t in missing_recs]:
        b = t.bounds()
        box = ((b[0] - left) / scale, (top - b[3]) / scale, (b[2] - left) / scale - 1, (top - b[1]) / scale - 1)
        draw.rectangle(box, outline=colour, width=1 if colour == OUTLINE else 3)
        if labels and (box[2] - box[0]) > 60:
            draw.text((box[0] + 3, box[1] + 2), t.id, fill=colour)
    draw.text((4, height - 14), f"{m.name}  {len(m.tiles)} tiles  {m.gsd_m} m/px  {m.crs}", fill=(255, 255, 255))
    path = Path(out) if out else folder.root / "preview.png"
    with atomic_path(path) as tmp:
        img.save(tmp, format="PNG")
    return path
