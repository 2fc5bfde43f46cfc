"""Local features: a registry of extractor configurations, their models and matchers, and per-tile caches.

>>> ext = get_extractor("aliked")            # doctest: +SKIP
>>> f0, f1 = ext.extract(img0), ext.extract(img1)  # doctest: +SKIP
>>> m = ext.matcher().match(f0, f1)           # doctest: +SKIP
"""

from wildnav.features.base import Features, Matches
from wildnav.features.extractor import Extractor, Matcher, configure_threads
from wildnav.features.loading import clear_extractor_cache, get_extractor
from wildnav.features.registry import CONFS, config_hash, resolve_conf

__all__ = [
    "CONFS",
    "Extractor",
    "Features",
    "Matcher",
    "Matches",
    "clear_extractor_cache",
    "config_hash",
    "configure_threads",
    "get_extractor",
    "resolve_conf",
]
