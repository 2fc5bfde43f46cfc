"""The state a procedural world is rendered in: season, sun, and changed ground (felled stands, new buildings, a
re-routed track), so that the same area can be photographed months or years after its map was made.

:class:`WorldState` () is the state every world had so far: summer, the sun at 45 deg in the north-west (azimuth
323.13 deg), nothing changed; it renders byte-identical pixels to those worlds. :func:`apply_changes` edits a
planned layout (its coarse land-cover cells, buildings and roads) and returns the mask of what it changed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from wildnav.errors import InvalidInputError
from wildnav.world.layout import (
    COARSE,
    LABEL_CLEARING,
    LABEL_FIELD,
    LABEL_FOREST,
    SUN,
    _Building,
    _Layout,
    _rect,
    _value_noise,
)

SEASONS = ("summer", "autumn", "winter", "spring")
DEFAULT_SUN_ELEVATION_DEG = 45.0
DEFAULT_SUN_AZIMUTH_DEG = math.degrees(math.atan2(SUN[0], -SUN[1])) % 360.0  # 323.13: the north-west
LABEL_FELLED = 5  # a felled stand: stumps and slash, no trees
MAX_CHANGE = 0.5


@dataclass(frozen=True)
class WorldState:
    """Season, sun and change of a procedural world (the defaults: the world as it was always rendered)."""

    season: str = "summer"
    sun_elevation_deg: float = DEFAULT_SUN_ELEVATION_DEG
    sun_azimuth_deg: float = DEFAULT_SUN_AZIMUTH_DEG  # clockwise from north, where the sun is
    change: float = 0.0  # share of the area changed (felled forest, new buildings, a re-routed track)
    change_seed: int = 1

    def __post_init__(self) -> None:
        if self.season not in SEASONS:
            raise InvalidInputError(f"--season must be one of {', '.join(SEASONS)}, got {self.season!r}")
        if not 5.0 <= self.sun_elevation_deg <= 90.0:
            raise InvalidInputError(f"--sun-elevation must be in [5, 90] deg, got {self.sun_elevation_deg:g}")
        if not 0.0 <= self.change <= MAX_CHANGE:
            raise InvalidInputError(f"--change must be in [0, {MAX_CHANGE:g}], got {self.change:g}")

    @property
    def is_default(self) -> bool:
        return self == WorldState()

    def sun_vector(self) -> np.ndarray:
        """Unit vector towards the sun in world pixels (x east, y south); shadows fall along its negative."""
        if math.isclose(self.sun_azimuth_deg % 360.0, DEFAULT_SUN_AZIMUTH_DEG, abs_tol=1e-9):
            return SUN  # the exact constant of every world so far (byte-identical pixels)
        a = math.radians(self.sun_azimuth_deg)
        return np.array([math.sin(a), -math.cos(a)])

    def shadow_scale(self) -> float:
        """A shadow's length per unit of height: 1 / tan(elevation) (1 at 45 deg)."""
        if self.sun_elevation_deg == DEFAULT_SUN_ELEVATION_DEG:
            return 1.0
        return 1.0 / math.tan(math.radians(self.sun_elevation_deg))

    def slug(self) -> str:
        """A file-name part naming the state (``winter-e20-a135-c0.10``)."""
        return (f"{self.season}-e{self.sun_elevation_deg:.4f}-a{self.sun_azimuth_deg:.4f}-c{self.change:.4f}"
                f"-s{self.change_seed}")  # fmt: skip

    def tags(self) -> dict[str, str]:
        return {"SEASON": self.season, "SUN_ELEVATION_DEG": f"{self.sun_elevation_deg:.4f}",
                "SUN_AZIMUTH_DEG": f"{self.sun_azimuth_deg:.4f}", "CHANGE": f"{self.change:.4f}",
                "CHANGE_SEED": str(self.change_seed)}  # fmt: skip


@dataclass(frozen=True)
class Changes:
    """What :func:`apply_changes` changed: a mask per coarse cell and counts."""

    mask: np.ndarray  # bool per coarse cell (COARSE x COARSE px)
    felled_cells: int
    new_buildings: int
    rerouted_roads: int

    @property
    def share(self) -> float:
        return float(self.mask.mean()) if self.mask.size else 0.0


def apply_changes(layout: _Layout, state: WorldState) -> tuple[_Layout, Changes]:
    """The layout with ``state.change`` of its area changed, and the mask of the changed cells.

    Most of the change is felled forest (blobs of forest cells, chosen by smooth noise, become
    :data:`LABEL_FELLED`), about 5 % new buildings on fields and clearings (with their yards), and one road's middle
    moved sideways by 25 m (the old and the new corridor count as changed)."""
    label = layout.coarse_label.copy()
    mask = np.zeros(label.shape, bool)
    if state.change <= 0:
        return layout, Changes(mask, 0, 0, 0)
    rng = np.random.default_rng([layout.seed, state.change_seed, 77])
    m = 1.0 / layout.gsd_m
    ch, cw = label.shape
    # one road re-routed: its middle third moved 25 m sideways
    roads = [r.copy() for r in layout.roads]
    rerouted = 0
    if roads:
        k = int(rng.integers(len(roads)))
        r = roads[k]
        n = len(r)
        if n >= 3:
            d = r[-1] - r[0]
            nrm = np.array([-d[1], d[0]]) / max(float(np.hypot(*d)), 1e-9)
            i0, i1 = n // 3, max(n // 3 + 1, 2 * n // 3)
            w = np.zeros(n)
            w[i0:i1] = 1.0
            w = np.convolve(w, np.ones(3) / 3, mode="same")
            new = r + (25.0 * m) * w[:, None] * nrm
            for poly in (r, new):
                for p in poly[max(i0 - 1, 0):i1 + 1]:
                    cx, cy = int(p[0] // COARSE), int(p[1] // COARSE)
                    rad = max(1, round((layout.road_width_px + 4 * m) / COARSE))
                    mask[max(cy - rad, 0):cy + rad + 1, max(cx - rad, 0):cx + rad + 1] = True
            roads[k] = new
            rerouted = 1
    # new buildings on fields and clearings
    target = state.change * label.size
    open_cells = np.argwhere((label == LABEL_FIELD) | (label == LABEL_CLEARING))
    buildings = list(layout.buildings)
    n_new = round(0.05 * target / max((14 * m / COARSE) ** 2, 1.0)) if len(open_cells) else 0
    for _ in range(n_new):
        cy, cx = open_cells[int(rng.integers(len(open_cells)))]
        x, y = (cx + 0.5) * COARSE, (cy + 0.5) * COARSE
        bw, bh = rng.uniform(8, 16) * m, rng.uniform(6, 10) * m
        poly = _rect(x, y, bw, bh, rng.uniform(0, math.pi))
        roof = (float(rng.uniform(90, 180)), float(rng.uniform(60, 110)), float(rng.uniform(50, 90)))
        buildings.append(_Building(poly, roof, rng.uniform(4, 8) * m))
        rad = math.ceil(max(bw, bh) / 2 / COARSE) + 1
        mask[max(cy - rad, 0):cy + rad + 1, max(cx - rad, 0):cx + rad + 1] = True
    # felled stands: the forest cells of the smoothest noise blobs, until the change reaches its share
    forest = label == LABEL_FOREST
    want = int(max(target - mask.sum(), 0))
    if want and forest.any():
        noise = _value_noise(0, 0, cw, ch, 60.0 * m / COARSE, layout.seed * 1000 + state.change_seed)
        cand = np.where(forest & ~mask, noise, -1.0)
        order = np.argsort(cand, axis=None)[::-1][:want]
        order = order[cand.ravel()[order] >= 0]
        felled = np.zeros(label.size, bool)
        felled[order] = True
        felled = felled.reshape(label.shape)
        label[felled] = LABEL_FELLED
        mask |= felled
    else:
        felled = np.zeros(label.shape, bool)
    changed = replace(layout, coarse_label=label, roads=roads, buildings=buildings)
    return changed, Changes(mask, int(felled.sum()), n_new, rerouted)
