"""A seeded synthetic "wild" area as a georeferenced GeoTIFF, for offline demos, tests and benchmarks.

:mod:`~wildnav.world.layout` plans the scene from the seed; :mod:`~wildnav.world.generate` renders and writes it
block by block (:func:`generate_world`).
"""

from wildnav.world.generate import generate_world, render_preview
from wildnav.world.layout import DEFAULT_CRS, DEFAULT_ORIGIN_LONLAT

__all__ = ["DEFAULT_CRS", "DEFAULT_ORIGIN_LONLAT", "generate_world", "render_preview"]
