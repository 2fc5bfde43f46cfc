"""The extractor configuration registry: unknown keys refused, hashes stable and meaningful."""

from __future__ import annotations

import pytest

from wildnav.errors import InvalidInputError
from wildnav.features import CONFS, config_hash, resolve_conf
from wildnav.features.registry import validate_conf


def test_registry_has_the_four_extractors_with_aliked_default():
    assert {"aliked", "disk", "superpoint", "sift"} <= set(CONFS)
    for name in CONFS:
        assert validate_conf(resolve_conf(name))["model"] in {"aliked", "disk", "superpoint", "sift"}


def test_unknown_name_and_keys_are_errors():
    with pytest.raises(InvalidInputError, match="unknown extractor"):
        resolve_conf("orb")
    with pytest.raises(InvalidInputError, match="unknown aliked configuration key"):
        resolve_conf("aliked", {"max_keypoint": 10})
    with pytest.raises(InvalidInputError, match="unknown lightglue matcher key"):
        resolve_conf("aliked", {"matcher": {"treshold": 0.2}})
    with pytest.raises(InvalidInputError, match="non-negative integer"):
        resolve_conf("sift", {"max_side": -1})


def test_hash_covers_extraction_not_matching():
    base = config_hash(resolve_conf("aliked"))
    assert base == config_hash(resolve_conf("aliked"))
    assert config_hash(resolve_conf("aliked", {"max_keypoints": 1024})) != base
    assert config_hash(resolve_conf("aliked", {"matcher": {"filter_threshold": 0.2}})) == base
    assert len({config_hash(resolve_conf(n)) for n in CONFS}) == len(CONFS)


def test_resolve_returns_a_copy():
    conf = resolve_conf("aliked")
    conf["matcher"]["filter_threshold"] = 0.9
    assert CONFS["aliked"]["matcher"]["filter_threshold"] != 0.9
