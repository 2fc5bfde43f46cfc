"""Unit tests of the pieces: ranking, acceptance checks, confidence model, result writers."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

from wildnav.acceptance import AcceptanceConfig, check_geometry, footprint_scale, is_degenerate
from wildnav.confidence import (
    confidence,
    confidence_features,
    conservative_intercept,
    fit_logistic,
)
from wildnav.errors import InvalidInputError
from wildnav.features.base import Features
from wildnav.localize import LocalizationResult, LocalizerConfig
from wildnav.localize.ranking import FALLBACK_WEIGHT, DescriptorIndex, mutual_nn_counts, rank_tiles, tile_scores
from wildnav.results import RESULT_COLUMNS, ResultsTable, Truth, geojson, results_csv_text, score, summarize


def _feats(desc: np.ndarray) -> Features:
    n = len(desc)
    return Features(np.zeros((n, 2), np.float32), np.linspace(1, 0, n).astype(np.float32), desc, (100, 100))


def _unit(rng, n, d=32):
    x = rng.normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_mutual_nn_ranks_the_tile_that_shares_descriptors():
    rng = np.random.default_rng(0)
    tiles = {f"t{i}": _feats(_unit(rng, 200)) for i in range(6)}
    shared = tiles["t4"].descriptors[:80] + 0.05 * _unit(rng, 80)
    photo = _feats((shared / np.linalg.norm(shared, axis=1, keepdims=True)).astype(np.float32))
    index = DescriptorIndex(tiles, max_keypoints=150)
    ranked = rank_tiles(photo, list(tiles), index, min_similarity=0.5)
    assert ranked[0].tile == "t4" and ranked[0].score >= 60 and ranked[1].score < 0.4 * ranked[0].score
    only = rank_tiles(photo, ["t1", "t2"], index)  # candidate ids narrow the search
    assert {s.tile for s in only} == {"t1", "t2"}
    # chunking gives the same counts as one block
    a = mutual_nn_counts(photo.descriptors, index.stack, chunk_elements=10)
    b = mutual_nn_counts(photo.descriptors, index.stack)
    assert np.array_equal(a, b)
    assert rank_tiles(Features.empty((10, 10), 32), ["t1"], index)[0].score == 0


def _noisy_copy(rng, desc, noise):
    x = desc + noise * _unit(rng, len(desc), desc.shape[1])
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_ranking_without_an_absolute_floor():
    """A photo whose true neighbours all lie below the similarity floors (another scale, another season) still
    ranks its tile first: the floors give way to the ratio test."""
    rng = np.random.default_rng(1)
    tiles = {f"t{i}": _feats(_unit(rng, 200, 128)) for i in range(6)}
    photo = _feats(_noisy_copy(rng, tiles["t2"].descriptors[:120], 3.0))  # cosine ~0.3 with their originals
    assert np.median((photo.descriptors * tiles["t2"].descriptors[:120]).sum(1)) < 0.4
    index = DescriptorIndex(tiles, max_keypoints=200)
    strict = rank_tiles(photo, list(tiles), index, min_similarity=0.7, low_similarity=0.5, fallback_ratio=None)
    assert max(s.score for s in strict) == 0  # nothing passes the floors: the landed ranking was empty
    ranked = rank_tiles(photo, list(tiles), index, min_similarity=0.7, low_similarity=0.5)
    assert ranked[0].tile == "t2" and ranked[0].score >= 20 * FALLBACK_WEIGHT
    assert ranked[1].score <= 0.1 * ranked[0].score
    # plain mutual neighbours without any floor would not separate the tiles: chance ones are everywhere
    plain = mutual_nn_counts(photo.descriptors, index.stack, min_similarity=-2.0)
    assert np.sort(plain)[-2] > 0.3 * plain.max()
    # with one tile passing the floors, the fallback stays off: the scores are the floor counts
    got = tile_scores(tiles["t4"].descriptors[:50], index.stack, min_similarity=0.7, low_similarity=0.5, low_weight=0.3)
    assert got[index.position["t4"]] == pytest.approx(50 * 1.3) and got.sum() == pytest.approx(50 * 1.3)


def test_acceptance_checks():
    cfg = AcceptanceConfig()
    ident = np.eye(3)
    args = {
        "work_size": (100, 80),
        "expected_scale": 1.0,
        "scale_known": True,
        "nadir_tile_px": (50, 40),
        "tile_size": (320, 256),
    }
    assert check_geometry(cfg, inliers=100, matches=120, h=ident, **args) is None
    assert check_geometry(cfg, inliers=5, matches=120, h=ident, **args) == "few_matches"
    assert check_geometry(cfg, inliers=20, matches=1000, h=ident, **args) == "low_inlier_ratio"
    mirror = np.diag([-1.0, 1.0, 1.0])
    assert check_geometry(cfg, inliers=100, matches=120, h=mirror, **args) == "degenerate_homography"
    big = np.diag([3.0, 3.0, 1.0])
    assert check_geometry(cfg, inliers=100, matches=120, h=big, **args) == "implausible_scale"
    far = {**args, "nadir_tile_px": (400.0, 40.0)}
    assert check_geometry(cfg, inliers=100, matches=120, h=ident, **far) == "outside_tile"
    assert footprint_scale(np.diag([2.0, 2.0, 1.0]), 10, 10) == pytest.approx(2.0)
    skew = np.array([[1.0, 0, 0], [0, 0.1, 0], [0, 0, 1]])
    assert is_degenerate(skew, 100, 80, 3.0) and not is_degenerate(ident, 100, 80, 3.0)
    bowtie = np.array([[1.0, 0, 0], [0, 1, 0], [-0.02, 0, 1]])  # sends part of the photo past infinity
    assert is_degenerate(bowtie, 100, 80, 3.0)
    assert is_degenerate(None, 100, 80, 3.0)


def test_confidence_model_and_fit():
    strong = confidence(confidence_features(300, 0.9, 0.0, 1.0))
    weak = confidence(confidence_features(6, 0.2, 0.7, 1.4))
    assert 0.0 <= weak < 0.5 <= strong <= 1.0
    rng = np.random.default_rng(1)
    x = rng.normal(size=(400, 2))
    y = (x[:, 0] + 0.5 * rng.normal(size=400)) > 0
    w, b = fit_logistic(x, y)
    assert w[0] > 1.0 and abs(w[1]) < 0.5
    b2 = conservative_intercept(x, ~y, w, b, max_wrong_share=0.01)
    sel = x @ w + b2 >= 0
    assert b2 <= b and (~y[sel]).mean() < 0.01


def test_config_keywords():
    cfg = LocalizerConfig.from_kwargs(top_k=5, min_inliers=30)
    assert cfg.top_k == 5 and cfg.acceptance.min_inliers == 30
    with pytest.raises(ValueError, match="unknown localizer option"):
        LocalizerConfig.from_kwargs(topk=5)


def _results() -> list[LocalizationResult]:
    fix = LocalizationResult("a.jpg", "fix", 60.1, 22.2, 12.34, 0.97, 150, "r0000_c0001", 1.2, 60.1, 22.2)
    fix.footprint_lonlat = [(22.19, 60.11), (22.21, 60.11), (22.21, 60.09), (22.19, 60.09)]
    score(fix, Truth(60.1001, 22.2))
    guess = LocalizationResult("b.jpg", "no_fix:low_confidence", confidence=0.2, inliers=20, tile="r0000_c0000")
    guess.guess_latitude, guess.guess_longitude = 60.2, 22.3
    score(guess, Truth(60.2, 22.3))
    return [fix, guess, LocalizationResult("c.jpg", "no_fix:unreadable_image")]


def test_results_csv_and_summary():
    rs = _results()
    rows = list(csv.reader(io.StringIO(results_csv_text(rs))))
    assert tuple(rows[0]) == RESULT_COLUMNS
    a = dict(zip(RESULT_COLUMNS, rows[1], strict=True))
    assert a["status"] == "fix" and float(a["error_m"]) == pytest.approx(11.1, abs=0.2)
    b = dict(zip(RESULT_COLUMNS, rows[2], strict=True))
    assert b["latitude"] == "" and b["error_m"] == "" and b["true_latitude"] != ""
    s = summarize(rs)
    assert (s.photos, s.fixes, s.with_truth, s.within_10, s.within_25, s.wrong) == (3, 1, 2, 0, 1, 0)
    text = "\n".join(s.lines())
    assert "within 10 m" in text and "unreadable_image 1" in text


@pytest.mark.parametrize("fmt", ["csv", "wildnav"])
def test_results_table_grows_a_row_at_a_time_as_the_full_render(tmp_path, fmt):
    rs = _results()
    rs[0].extra["frame_age_s"] = 0.25
    out = tmp_path / "r.csv"
    table = ResultsTable(out, fmt, corrected=True, extra_columns=("frame_age_s",))
    assert table.write() == out and out.read_text() == results_csv_text([], fmt, extra_columns=("frame_age_s",))
    for i, r in enumerate(rs, 1):
        table.add(r)
        table.write()
        assert len(table) == i
        assert out.read_text() == results_csv_text(rs[:i], fmt, corrected=True, extra_columns=("frame_age_s",))
    assert not [p for p in tmp_path.iterdir() if p != out]  # no temporary file left beside it
    with pytest.raises(InvalidInputError, match="unknown results format"):
        ResultsTable(out, "xml")


def test_geojson_keeps_best_guesses():
    gj = geojson(_results())
    json.dumps(gj)
    kinds = [f["properties"]["kind"] for f in gj["features"]]
    assert kinds.count("fix") == 1 and kinds.count("guess") == 1 and "footprint" in kinds
    assert "truth_track" in kinds


def test_localizer_config_groups_take_flat_names():
    from dataclasses import fields

    from wildnav.localize.config import GROUPS

    names = [f.name for cls in GROUPS.values() for f in fields(cls)]
    assert len(names) == len(set(names))  # a flat name belongs to one group only
    cfg = LocalizerConfig.from_kwargs(top_k=5, max_work_pixels=0, assumed_tilt_deg=8.0, min_inliers=30,
                                      early_stop=False, warm_up=False)
    assert (cfg.ranking.top_k, cfg.views.max_work_pixels, cfg.position.assumed_tilt_deg) == (5, 0, 8.0)
    assert (cfg.acceptance.min_inliers, cfg.decision.early_stop, cfg.warm_up) == (30, False, False)
    assert cfg.top_k == 5 and cfg.min_inliers == 30  # flat reads
    changed = cfg.updated(ransac_px=2.5)
    assert changed.verification.ransac_px == 2.5 and cfg.verification.ransac_px == 4.0  # a copy
    assert LocalizerConfig.from_kwargs(**changed.flat()) == changed
    with pytest.raises(AttributeError):
        _ = cfg.no_such_option
    with pytest.raises(InvalidInputError, match="unknown localizer option"):
        cfg.updated(topk=5)


def test_a_refused_tile_hands_its_place_to_its_twin_on_another_layer():
    from types import SimpleNamespace as Ns

    from wildnav.localize.localizer import _best_layer, _twin_next

    v, w = object(), object()  # two views of the photo
    ranked = [(v, Ns(tile="a@l1", score=9.0)), (v, Ns(tile="b", score=8.0)), (v, Ns(tile="a", score=7.0)),
              (w, Ns(tile="a@l2", score=6.0)), (v, Ns(tile="a@l2", score=0.0))]  # fmt: skip
    picked = _best_layer(ranked)
    assert [(x is v, s.tile) for x, s in picked] == [(True, "a@l1"), (True, "b"), (False, "a@l2")]
    refused, accepted = Ns(reason="few_matches", tile=Ns(id="a@l1")), Ns(reason=None, tile=Ns(id="a@l1"))
    assert not _twin_next(accepted, ranked, list(picked), 0)  # an accepted hypothesis keeps its place
    assert _twin_next(refused, ranked, picked, 0)
    assert [s.tile for _, s in picked] == ["a@l1", "a", "b", "a@l2"]  # the original twin next, same view
    # the twin refused as well: no other twin of that view shares a descriptor (a@l2 of view v scores 0)
    assert not _twin_next(Ns(reason="few_matches", tile=Ns(id="a")), ranked, picked, 1)
    assert not _twin_next(Ns(reason="few_matches", tile=Ns(id="b")), ranked, picked, 2)  # a tile without twins


def test_layer_tiles_never_push_out_the_original_tiles_the_map_alone_would_verify():
    from types import SimpleNamespace as Ns

    from wildnav.localize.localizer import _base_kept, _best_layer

    v = object()
    ranked = [(v, Ns(tile=t, score=sc)) for t, sc in
              (("x@l1", 9.0), ("y@l1", 8.5), ("x", 8.0), ("z", 7.0), ("y", 6.0), ("w", 5.0), ("q", 0.0))]  # fmt: skip
    picked = _best_layer(ranked)[:2]  # budget 2: the two layer tiles take both places
    assert [s.tile for _, s in picked] == ["x@l1", "y@l1"]
    # the original map would verify x and z: x is there through its twin (and its refusal hands on), z is added
    assert [s.tile for _, s in _base_kept(ranked, picked, 2)] == ["z"]
    assert _base_kept(ranked, _best_layer(ranked)[:4], 2) == []  # both there already


def test_view_plan_searches_the_given_rotations_only_without_a_heading():
    from wildnav.localize.config import ViewConfig
    from wildnav.localize.views import ViewPlanner
    from wildnav.metadata import PhotoMetadata

    image = np.zeros((120, 160, 3), np.uint8)
    planner = ViewPlanner(ViewConfig(), feature_gsd_m=1.0, tile_gsd_m=0.5, tile_long_side=1400)
    bare = PhotoMetadata(path="p.png", width=160, height=120)
    headed = PhotoMetadata(path="p.png", width=160, height=120, gimbal_yaw_deg=30.0, gimbal_pitch_deg=-90.0)
    n_scales = len(ViewConfig().unknown_scale_fractions)  # no GSD: one view per unknown-scale fraction
    full = sorted({v.rotation_deg for v in planner.plan(image, bare)})
    assert full == [float(r) for r in range(0, 360, 45)]
    given = planner.plan(image, bare, rotations=[270, 90.0])
    assert [v.rotation_deg for v in given] == [270.0] * n_scales + [90.0] * n_scales  # in the order given
    assert headed.heading_deg is not None  # a known heading wins over the given rotations
    assert {v.rotation_deg for v in planner.plan(image, headed, rotations=[270.0])} == {headed.heading_deg}
    invariant = ViewPlanner(ViewConfig(), 1.0, 0.5, 1400, rotation_invariant=True)
    assert {v.rotation_deg for v in invariant.plan(image, bare, rotations=[270.0])} == {0.0}


def test_central_crop_keeps_the_views_scale_and_maps_photo_pixels_to_it():
    from wildnav.localize.heading import central_crop
    from wildnav.localize.views import make_view

    rng = np.random.default_rng(0)
    photo = rng.integers(0, 255, (300, 400, 3), np.uint8)
    view = make_view(photo, 45.0, 0.8)
    crop = central_crop(view, 40_000)
    h, w = crop.image.shape[:2]
    H, W = view.image.shape[:2]
    assert h * w <= 40_000 and abs(w / h - W / H) < 0.02  # the budget, in the view's aspect
    assert crop.scale == view.scale and crop.rotation_deg == view.rotation_deg and crop.features is None
    x0, y0 = (W - w) // 2, (H - h) // 2
    assert np.array_equal(crop.image, view.image[y0 : y0 + h, x0 : x0 + w])
    p = np.array([200.0, 150.0, 1.0])  # the photo's centre lands where the view puts it, less the cut
    assert np.allclose((crop.affine @ p)[:2], (view.affine @ p)[:2] - (x0, y0))
    assert central_crop(view, H * W) is not view and central_crop(view, H * W).image is view.image  # small: whole


def test_early_stop_skips_weaker_tiles_after_a_strong_hypothesis_only():
    from types import SimpleNamespace as Ns

    from wildnav.localize.config import DecisionConfig
    from wildnav.localize.decision import skippable

    tiles = {"a": Ns(contains=lambda lon, lat: True), "b": Ns(contains=lambda lon, lat: False)}
    rest = [Ns(tile="b", score=7.0)]  # ranked 0.7 x the accepted tile

    def hyp(inliers: int) -> Ns:
        return Ns(reason=None, lonlat=(24.0, 60.0), inliers=inliers, rank_score=10.0)

    cfg = DecisionConfig()
    assert skippable([hyp(59)], rest, tiles, cfg) is None  # a weak fix: tile b is verified
    skipped = skippable([hyp(60)], rest, tiles, cfg)  # a strong one: b counts as a disagreeing proxy
    assert skipped is not None and skipped[0][1] == pytest.approx(0.7)
    assert skippable([hyp(500)], [Ns(tile="b", score=7.6)], tiles, cfg) is None  # above the strong ratio
    assert skippable([hyp(500)], rest, tiles, DecisionConfig(early_stop_strong_inliers=0)) is None  # rule off
    assert skippable([hyp(20)], [Ns(tile="b", score=5.0)], tiles, cfg)[0][1] == pytest.approx(0.5)  # the base ratio
    overlapping = skippable([hyp(20)], [Ns(tile="a", score=9.0)], tiles, cfg)
    assert [(s.tile, proxy) for s, proxy in overlapping] == [("a", None)]  # it holds the fix: it would agree


def test_a_fit_does_not_depend_on_the_order_of_the_matches():
    """MAGSAC's draws follow the correspondences' order: a fit takes them in the order of their tile points, so
    the same matches listed in another order (another runtime's photo keypoints) give the same hypothesis."""
    import cv2
    from affine import Affine

    from wildnav.localize.config import PositionConfig, VerificationConfig
    from wildnav.localize.position import PositionEstimator
    from wildnav.localize.verification import Hypothesis, Verifier
    from wildnav.localize.views import make_view
    from wildnav.mapformat import TileRecord

    crs, t = "EPSG:32634", Affine(0.3, 0, 400000, 0, -0.3, 6700000)
    tile = TileRecord("r0000_c0000", "tiles/r0000_c0000.tif", 0, 0, 1400, 1200, tuple(t)[:6],
                      TileRecord.corners_for(t, crs, 1400, 1200), 1.0, "ab" * 32, crs=crs)  # fmt: skip
    view = make_view(np.zeros((480, 640, 3), np.uint8), 0.0, 1.0, expected_scale=0.8)
    rng = np.random.default_rng(2)
    h = np.array([[0.8, 0.05, 300.0], [-0.05, 0.8, 250.0], [1e-5, 0.0, 1.0]])
    p0 = rng.uniform([0, 0], [640, 480], (150, 2))
    p1 = cv2.perspectiveTransform(p0[None], h)[0] + rng.normal(0, 1.0, (150, 2))
    p1[100:] = rng.uniform([0, 0], [1400, 1200], (50, 2))  # outliers
    verifier = Verifier({}, None, VerificationConfig(), AcceptanceConfig(), PositionEstimator(PositionConfig(), 0.3))

    def fit(order: np.ndarray) -> Hypothesis:
        return verifier.fit(Hypothesis(view, tile, 10.0), p0[order], p1[order], nadir_orig=(320.0, 240.0),
                            camera=None, altitude_m=None)  # fmt: skip

    a, b = fit(np.arange(150)), fit(rng.permutation(150))
    assert a.reason is None and 95 <= a.inliers <= 100
    assert b.inliers == a.inliers and np.array_equal(a.h, b.h) and a.lonlat == b.lonlat
    # the homography is the least-squares fit on MAGSAC's inliers: a 1e-5 px change of the input (another runtime's
    # keypoints) moves it by about as much, where MAGSAC's own model of its best draw may jump
    assert np.allclose(a.h, cv2.findHomography(a.pts_work[a.inlier_mask], a.pts_tile[a.inlier_mask], 0)[0])
    p0 = p0 + rng.uniform(-1e-5, 1e-5, p0.shape)
    c = fit(np.arange(150))
    centre = np.array([[[320.0, 240.0]]])
    assert c.inliers == a.inliers
    assert np.abs(cv2.perspectiveTransform(centre, c.h) - cv2.perspectiveTransform(centre, a.h)).max() < 1e-3
