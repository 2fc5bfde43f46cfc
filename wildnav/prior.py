"""Prior-driven search: which tiles to rank, given a prior disc or the last fixes of a flight.

A search disc (:class:`wildnav.localize.Prior`) is a centre (lat, lon) and a radius in metres. Only tiles whose
footprint polygon (its four corners from ``map.json``) meets the disc are ranked: the map answers that
(:meth:`wildnav.mapformat.MapManifest.tiles_meeting_disc`). Along a flight, :class:`SearchPlanner` centres the
disc on the last fix and grows its radius with the time since that fix times a maximum speed; after ``max_misses``
photos in a row without a fix it falls back to a cold start (the whole map) until the next fix.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from wildnav.geo import local_transformer
from wildnav.localize.result import Prior
from wildnav.mapformat import MapManifest

__all__ = ["SearchPlanner", "local_transformer", "map_centre", "tiles_in_disc"]

log = logging.getLogger(__name__)


def map_centre(manifest: MapManifest) -> tuple[float, float]:
    """(lat, lon) of the mean of the map's tile corners: the origin of its local frame."""
    return manifest.centre()


def tiles_in_disc(manifest: MapManifest, disc: Prior) -> list[str]:
    """Ids of the tiles whose footprint intersects ``disc`` (manifest order): :meth:`MapManifest.tiles_meeting_disc`."""
    return manifest.tiles_meeting_disc(disc.latitude, disc.longitude, disc.radius_m)


@dataclass
class SearchPlanner:
    """The search disc for the next photo of a flight, from a ``--prior`` and the fixes so far.

    ``region(t)`` is ``None`` for a cold start (rank the whole map). After a fix at time ``t0`` with
    1-sigma ``sigma_m`` the disc is centred on it with radius
    ``max(min_radius_m, 3 sigma_m) + max_speed_mps * (t - t0)``; a photo without a time counts
    ``photo_interval_s`` after the previous one.
    """

    max_speed_mps: float = 25.0
    min_radius_m: float = 150.0
    max_misses: int = 3
    photo_interval_s: float = 2.0
    prior: Prior | None = None
    _last: tuple[float, float, float, float] | None = None  # lat, lon, t, sigma
    _misses: int = 0
    _clock: float = 0.0

    def _time(self, t: float | None) -> float:
        return t if t is not None else self._clock + self.photo_interval_s

    def region(self, t: float | None = None) -> Prior | None:
        """The disc to search for a photo taken at ``t`` (seconds), or ``None`` for the whole map."""
        if self._misses >= self.max_misses:
            return None
        if self._last is None:
            return self.prior
        lat, lon, t0, sigma = self._last
        dt = max(0.0, self._time(t) - t0)
        return Prior(lat, lon, max(self.min_radius_m, 3.0 * sigma) + self.max_speed_mps * dt)

    def record_fix(self, lat: float, lon: float, t: float | None = None, sigma_m: float = 0.0) -> None:
        """A photo at ``t`` was localized (and accepted) at ``(lat, lon)``."""
        t = self._time(t)
        self._clock = t
        self._last = (lat, lon, t, sigma_m)
        self._misses = 0

    def record_miss(self, t: float | None = None) -> None:
        """A photo at ``t`` gave no (accepted) fix."""
        self._clock = self._time(t)
        self._misses += 1
        if self._misses == self.max_misses:
            log.info("%d photos without a fix: cold start over the whole map", self._misses)
            self._last = None
            self.prior = None

    @property
    def misses(self) -> int:
        return self._misses
