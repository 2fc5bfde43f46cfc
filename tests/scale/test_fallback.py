"""A combination of extractors (``--extractor A+B``): a photo the first cannot fix goes to the next."""

from __future__ import annotations

from pathlib import Path

import pytest

from wildnav.errors import InvalidInputError
from wildnav.localize import build_localizer, localize_file
from wildnav.localize.fallback import FallbackLocalizer


def test_a_photo_the_first_cannot_fix_is_fixed_by_the_next(small_world_map: Path, sift_flight: list[Path]) -> None:
    never, _ = build_localizer(small_world_map, "sift", min_confidence=1.01)  # no confidence reaches 1.01: no fix
    plain, _ = build_localizer(small_world_map, "sift")
    chain = FallbackLocalizer([never, plain], ["strict", "sift"])
    alone = localize_file(plain, sift_flight[0])
    assert alone.is_fix
    r = localize_file(chain, sift_flight[0])
    assert r.is_fix and r.extra["extractor"] == "sift"
    assert (r.latitude, r.longitude) == (alone.latitude, alone.longitude)  # the second localizer's own fix
    first_only = FallbackLocalizer([never, never], ["strict", "strict-again"]).localize(sift_flight[0])
    assert not first_only.is_fix and first_only.extra["tried"] == ["strict", "strict-again"]
    assert chain.decode_long_side == max(never.decode_long_side, plain.decode_long_side)
    assert chain.manifest is never.manifest  # the map, tiles, config and extractor are the first one's
    assert (chain.tiles, chain.config, chain.extractor) == (never.tiles, never.config, never.extractor)
    assert "__getattr__" not in vars(FallbackLocalizer)
    with pytest.raises(AttributeError):
        _ = chain.ranker  # no forwarding: a stage of the first localizer is not the chain's


def test_extractor_combinations_by_name(small_world_map: Path) -> None:
    loc, note = build_localizer(small_world_map, "sift+sift")
    assert isinstance(loc, FallbackLocalizer) and "sift, then sift" in note
    with pytest.raises(InvalidInputError, match="two extractors"):
        build_localizer(small_world_map, "sift+")
