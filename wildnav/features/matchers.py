"""Matchers: LightGlue (kornia, weights loaded from local files) and mutual nearest neighbours + ratio test."""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

import numpy as np

from wildnav.errors import WeightsError
from wildnav.features.base import Features, Matches
from wildnav.features.extractor import Matcher
from wildnav.features.weights import find_weights, require_weights

log = logging.getLogger(__name__)
_LOCK = threading.Lock()
_LIGHTGLUE: dict[tuple[str, str, str], Any] = {}


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """``torch.load`` a weight file as data only (``weights_only=True``), with one clear error on failure."""
    import torch

    try:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle errors, zip errors, refused globals
        raise WeightsError(f"cannot read weights file {path}: {exc.__class__.__name__}: {exc}") from exc
    if not isinstance(state, dict):
        raise WeightsError(f"weights file {path} does not hold a state dict (got {type(state).__name__})")
    return state


def load_into(module: Any, state: dict[str, Any], path: str | Path, allowed_missing: tuple[str, ...] = ()) -> None:
    """Load ``state`` into ``module``; a missing learned parameter or a shape mismatch is a WeightsError."""
    try:
        result = module.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # size mismatch
        raise WeightsError(f"weights file {path} has the wrong layout: {str(exc).splitlines()[0]}") from exc
    missing = [k for k in result.missing_keys if k not in allowed_missing]
    if missing:
        raise WeightsError(
            f"weights file {path} has the wrong layout: {len(missing)} missing parameter(s), e.g. {missing[:3]}"
        )
    if result.unexpected_keys:
        log.debug("ignored %d unexpected keys in %s", len(result.unexpected_keys), path)


def lightglue_model(features: str, weights_key: str, device: str, matcher_conf: dict[str, Any]) -> Any:
    """A kornia LightGlue with weights read from the local file ``weights_key`` (no download), cached."""
    import torch
    from kornia.feature import LightGlue

    path = require_weights(weights_key)
    key = (features, device, str(path), repr(sorted(matcher_conf.items())))
    with _LOCK:
        if key in _LIGHTGLUE:
            return _LIGHTGLUE[key]
        conf = {k: v for k, v in LightGlue.features[features].items() if k != "weights"}
        for k in ("filter_threshold", "depth_confidence", "width_confidence"):
            conf[k] = matcher_conf[k]
        model = LightGlue(features=None, **conf)
        state = load_checkpoint(path)
        state = {k.removeprefix("matcher."): v for k, v in state.items()}
        for i in range(model.conf.n_layers):
            state = {k.replace(f"self_attn.{i}", f"transformers.{i}.self_attn"): v for k, v in state.items()}
            state = {k.replace(f"cross_attn.{i}", f"transformers.{i}.cross_attn"): v for k, v in state.items()}
        params = {n for n, _ in model.named_parameters()}
        buffers = tuple(n for n, _ in model.named_buffers() if n not in params)
        load_into(model, state, path, allowed_missing=buffers)
        model = model.eval().to(torch.device(device))
        _LIGHTGLUE[key] = model
        return model


def _empty() -> Matches:
    return Matches(np.zeros((0, 2), np.int64), np.zeros((0,), np.float32))


class LightGlueMatcher(Matcher):
    """kornia LightGlue on cached keypoints (original pixels) and descriptors."""

    def __init__(self, features: str, weights_key: str, device: str, conf: dict[str, Any]) -> None:
        self.device = device
        self.model = lightglue_model(features, weights_key, device, conf)

    def match(self, f0: Features, f1: Features) -> Matches:
        if len(f0) == 0 or len(f1) == 0:
            return _empty()
        import torch

        dev = torch.device(self.device)

        def side(f: Features) -> dict[str, Any]:
            return {
                "keypoints": torch.from_numpy(np.ascontiguousarray(f.keypoints, np.float32))[None].to(dev),
                "descriptors": torch.from_numpy(np.ascontiguousarray(f.descriptors, np.float32))[None].to(dev),
                "image_size": torch.tensor([list(f.image_size)], dtype=torch.float32, device=dev),
            }

        with torch.inference_mode():
            out = self.model({"image0": side(f0), "image1": side(f1)})
        idx = out["matches"][0].cpu().numpy().astype(np.int64).reshape(-1, 2)
        scores = out["scores"][0].cpu().numpy().astype(np.float32).reshape(-1)
        return Matches(idx, scores)


class MutualNNMatcher(Matcher):
    """Mutual nearest neighbours on L2-normalised descriptors, with Lowe's ratio test."""

    def __init__(self, ratio: float = 0.8, min_similarity: float = 0.0) -> None:
        self.ratio = float(ratio)
        self.min_similarity = float(min_similarity)

    def match(self, f0: Features, f1: Features) -> Matches:
        if len(f0) == 0 or len(f1) == 0:
            return _empty()
        import torch

        with torch.inference_mode():
            sim_t = torch.from_numpy(np.ascontiguousarray(f0.descriptors, np.float32)) @ torch.from_numpy(
                np.ascontiguousarray(f1.descriptors, np.float32)
            ).T
            top = torch.topk(sim_t, k=min(2, sim_t.shape[1]), dim=1)
            nn10 = torch.argmax(sim_t, dim=0).numpy()
        vals, idx = top.values.numpy(), top.indices.numpy()
        nn01, best = idx[:, 0], vals[:, 0]
        i0 = np.arange(len(f0))
        keep = nn10[nn01] == i0
        keep &= best >= self.min_similarity
        if self.ratio < 1.0 and vals.shape[1] > 1:
            second = vals[:, 1]
            d1 = np.sqrt(np.maximum(2.0 - 2.0 * best, 0.0))
            d2 = np.sqrt(np.maximum(2.0 - 2.0 * second, 0.0))
            keep &= d1 < self.ratio * d2
        idx = np.stack([i0[keep], nn01[keep]], axis=1).astype(np.int64)
        return Matches(idx, best[keep].astype(np.float32))


def make_matcher(conf: dict[str, Any], device: str) -> Matcher:
    """The matcher described by a configuration's ``matcher`` entry."""
    m = conf["matcher"]
    if m["type"] == "mnn":
        return MutualNNMatcher(m["ratio"], m["min_similarity"])
    if find_weights(m["weights"]) is None and m.get("fallback_ratio", 0) > 0:
        log.info("%s weights not found; matching with mutual nearest neighbours + ratio test", m["weights"])
        return MutualNNMatcher(m["fallback_ratio"])
    return LightGlueMatcher(m["features"], m["weights"], device, m)
