"""The output tile grid: one projected CRS, square pixels, fixed-size tiles with overlap.

The grid is snapped so that every tile is exactly ``tile_width`` x ``tile_height`` pixels, the pixel edges
fall on multiples of the GSD (offset by an optional ``anchor``, e.g. the source raster's own pixel grid, so
that no resampling happens when CRS and GSD match), and tile ``(row, col)`` starts ``col * step_x`` /
``row * step_y`` pixels from the grid origin with ``step = round(tile_size * (1 - overlap))``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from affine import Affine
from pyproj import CRS
from rasterio.warp import transform_bounds

from wildnav.errors import InvalidInputError
from wildnav.geo import LngLatBbox
from wildnav.mapformat import tile_id

# pixel edges closer than this fraction of a pixel to a grid line are treated as on it (float noise: a double
# carries ~1e-9 px at 1e7 px from the origin). 1e-3 was too coarse: a bbox edge 5.6e-4 px past a grid line
# was left uncovered by 0.17 mm at 0.3 m/px (found by the hypothesis test of the tile math)
_SNAP_EPS = 1e-6


def crs_string(crs: CRS) -> str:
    """``"EPSG:nnnn"`` when the CRS has an EPSG code, else its WKT."""
    code = crs.to_epsg()
    return f"EPSG:{code}" if code else crs.to_wkt()


def step_px(size: int, overlap: float) -> int:
    """Distance in pixels between the origins of adjacent tiles."""
    if not 0.0 <= overlap < 1.0:
        raise InvalidInputError(f"overlap must be in [0, 1), got {overlap}")
    return max(1, round(size * (1.0 - overlap)))


def tiles_along(extent_px: int, size: int, step: int) -> int:
    """Number of tiles of ``size`` px at ``step`` px needed to cover ``extent_px`` pixels."""
    if extent_px <= size:
        return 1
    return math.ceil((extent_px - size) / step) + 1


@dataclass(frozen=True)
class OutputGrid:
    """A regular grid of overlapping output tiles in a projected CRS (row 0 is the north edge)."""

    crs: str
    gsd: float
    tile_width: int
    tile_height: int
    step_x: int
    step_y: int
    origin_x: float  # map x of the grid's west edge
    origin_y: float  # map y of the grid's north edge
    rows: int
    cols: int

    @property
    def pyproj_crs(self) -> CRS:
        return CRS.from_user_input(self.crs)

    @property
    def overlap(self) -> tuple[float, float]:
        """Actual overlap fractions (x, y) after rounding the step to whole pixels."""
        return 1.0 - self.step_x / self.tile_width, 1.0 - self.step_y / self.tile_height

    def tile_transform(self, row: int, col: int) -> Affine:
        """Pixel -> map affine transform of tile ``(row, col)``."""
        return Affine(
            self.gsd, 0.0, self.origin_x + col * self.step_x * self.gsd,
            0.0, -self.gsd, self.origin_y - row * self.step_y * self.gsd,
        )  # fmt: skip

    def tile_bounds(self, row: int, col: int) -> tuple[float, float, float, float]:
        """(left, bottom, right, top) of tile ``(row, col)`` in map units."""
        t = self.tile_transform(row, col)
        return t.c, t.f - self.tile_height * self.gsd, t.c + self.tile_width * self.gsd, t.f

    def cells(self) -> list[tuple[int, int]]:
        """Every ``(row, col)`` in row-major order."""
        return [(r, c) for r in range(self.rows) for c in range(self.cols)]

    def ids(self) -> list[str]:
        return [tile_id(r, c) for r, c in self.cells()]

    def to_json(self) -> dict[str, object]:
        ox, oy = self.overlap
        return {
            "rows": self.rows,
            "cols": self.cols,
            "origin": [self.origin_x, self.origin_y],
            "step_px": [self.step_x, self.step_y],
            "overlap_actual": [round(ox, 6), round(oy, 6)],
            "tile_size_px": [self.tile_width, self.tile_height],
        }


def _snap_down(v: float, gsd: float, anchor: float) -> float:
    k = (v - anchor) / gsd
    return anchor + math.floor(k + _SNAP_EPS) * gsd


def _snap_up(v: float, gsd: float, anchor: float) -> float:
    k = (v - anchor) / gsd
    return anchor + math.ceil(k - _SNAP_EPS) * gsd


def make_grid(
    bounds: tuple[float, float, float, float],
    crs: CRS | str,
    gsd: float,
    tile_size: tuple[int, int],
    overlap: float,
    anchor: tuple[float, float] = (0.0, 0.0),
) -> OutputGrid:
    """The grid covering map-unit ``bounds`` (left, bottom, right, top) in ``crs``."""
    if not (gsd > 0 and math.isfinite(gsd)):
        raise InvalidInputError(f"GSD must be a positive number of metres, got {gsd}")
    width, height = tile_size
    if width < 16 or height < 16:
        raise InvalidInputError(f"tile size must be at least 16x16 px, got {width}x{height}")
    left, bottom, right, top = bounds
    x0 = _snap_down(left, gsd, anchor[0] % gsd)
    y0 = _snap_up(top, gsd, anchor[1] % gsd)
    extent_x = max(1, math.ceil((right - x0) / gsd - _SNAP_EPS))
    extent_y = max(1, math.ceil((y0 - bottom) / gsd - _SNAP_EPS))
    sx, sy = step_px(width, overlap), step_px(height, overlap)
    return OutputGrid(
        crs=crs_string(CRS.from_user_input(crs)),
        gsd=gsd,
        tile_width=width,
        tile_height=height,
        step_x=sx,
        step_y=sy,
        origin_x=x0,
        origin_y=y0,
        rows=tiles_along(extent_y, height, sy),
        cols=tiles_along(extent_x, width, sx),
    )


def bbox_to_crs(bbox: LngLatBbox, crs: CRS | str) -> tuple[float, float, float, float]:
    """A WGS84 bbox as (left, bottom, right, top) in ``crs``, densified so curved edges are covered."""
    return tuple(transform_bounds("EPSG:4326", CRS.from_user_input(crs), *bbox, densify_pts=51))  # type: ignore[return-value]


def crs_to_bbox(bounds: tuple[float, float, float, float], crs: CRS | str) -> LngLatBbox:
    """Map-unit bounds in ``crs`` as a densified WGS84 bbox."""
    w, s, e, n = transform_bounds(CRS.from_user_input(crs), "EPSG:4326", *bounds, densify_pts=51)
    return LngLatBbox(w, s, e, n)


def intersects(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> bool:
    """Whether two (left, bottom, right, top) boxes overlap with a positive area."""
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]
