"""A combination of extractors (``--extractor A+B``): a photo the first cannot fix goes to the next."""

from __future__ import annotations

from pathlib import Path

import pytest

from wildnav.errors import InvalidInputError
from wildnav.localize import build_localizer, localize_file
from wildnav.localize.fallback import FallbackLocalizer
from wildnav.localize.result import LocalizationResult


def test_a_photo_the_first_cannot_fix_is_fixed_by_the_next(small_world_map: Path, sift_flight: list[Path]) -> None:
    never, _ = build_localizer(small_world_map, "sift", min_confidence=1.01)  # no confidence reaches 1.01: no fix
    plain, _ = build_localizer(small_world_map, "sift")
    # a first localizer with the second's options that finds nothing (its trust bar is the second's)
    blind, _ = build_localizer(small_world_map, "sift")
    blind.localize = lambda *a, filename=None, **k: LocalizationResult(filename or "", "no_fix:few_matches")
    chain = FallbackLocalizer([blind, plain], ["blind", "sift"])
    alone = localize_file(plain, sift_flight[0])
    assert alone.is_fix
    r = localize_file(chain, sift_flight[0])
    assert r.is_fix and r.extra["extractor"] == "sift"
    assert (r.latitude, r.longitude) == (alone.latitude, alone.longitude)  # the second localizer's own fix
    # the same fix after a first localizer that would not have trusted it (confidence < its 1.01): not reported
    strict = localize_file(FallbackLocalizer([never, plain], ["strict", "sift"]), sift_flight[0])
    assert not strict.is_fix and strict.latitude is None and strict.extra["untrusted"] == {"sift": "low_confidence"}
    first_only = FallbackLocalizer([never, never], ["strict", "strict-again"]).localize(sift_flight[0])
    assert not first_only.is_fix and first_only.extra["tried"] == ["strict", "strict-again"]
    assert chain.decode_long_side == max(blind.decode_long_side, plain.decode_long_side)
    assert chain.manifest is blind.manifest  # the map, tiles, config and extractor are the first one's
    assert (chain.tiles, chain.config, chain.extractor) == (blind.tiles, blind.config, blind.extractor)
    assert "__getattr__" not in vars(FallbackLocalizer)
    with pytest.raises(AttributeError):
        _ = chain.ranker  # no forwarding: a stage of the first localizer is not the chain's


def test_extractor_combinations_by_name(small_world_map: Path) -> None:
    loc, note = build_localizer(small_world_map, "sift+sift")
    assert isinstance(loc, FallbackLocalizer) and "sift, then sift" in note
    with pytest.raises(InvalidInputError, match="two extractors"):
        build_localizer(small_world_map, "sift+")
