"""LightGlue on ONNX Runtime, with kornia's adaptive depth and width.

The export (:mod:`wildnav.features.onnx_export`) cuts LightGlue at its layers; this module runs them and makes,
in numpy, the decisions kornia's ``LightGlue._forward`` makes between them for one image pair: stop after layer
``i`` when the share of confident tokens exceeds ``depth_confidence`` (early stopping), drop the points that are
confidently unmatchable (``width_confidence``, point pruning), then the log assignment of the last layer run and
the mutual-best filter at ``filter_threshold``. The matches are those of the torch matcher to float rounding.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from wildnav.errors import WeightsError
from wildnav.features.base import Features, Matches
from wildnav.features.extractor import Matcher
from wildnav.features.onnx_models import (
    LIGHTGLUE_KEYS,
    LIGHTGLUE_LAYERS,
    check_file,
    exported_files,
    on_gpu,
    read_meta,
    session,
)

# kornia LightGlue.pruning_keypoint_thresholds: point pruning runs while an image has more points than this
PRUNING_MIN_KPTS = {"cpu": -1, "cuda": 1536}


def confidence_threshold(layer: int, n_layers: int = LIGHTGLUE_LAYERS) -> np.float32:
    """kornia ``LightGlue.confidence_threshold`` (kept as a float32 buffer there)."""
    return np.float32(min(max(0.8 + 0.1 * math.exp(-4.0 * layer / n_layers), 0), 1))


def normalize_keypoints(kpts: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """kornia ``normalize_keypoints``: ``(k - size / 2) / (max(size) / 2)`` in float32."""
    s = np.asarray(size, np.float32)
    return ((kpts.astype(np.float32) - s / np.float32(2)) / (s.max() / np.float32(2))).astype(np.float32)


def filter_matches(scores: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """kornia ``filter_matches`` on the ``(M, N)`` log assignment: matched ``(i, j)`` pairs and their scores."""
    m0, m1 = scores.argmax(axis=1), scores.argmax(axis=0)
    max0 = np.take_along_axis(scores, m0[:, None], axis=1)[:, 0]
    mutual0 = np.arange(len(m0)) == m1[m0]
    mscores0 = np.where(mutual0, np.exp(max0), np.float32(0)).astype(np.float32)
    valid0 = mutual0 & (mscores0 > np.float32(threshold))
    i0 = np.flatnonzero(valid0)
    return np.stack([i0, m0[i0]], axis=1).astype(np.int64), mscores0[i0]


class OnnxLightGlueMatcher(Matcher):
    """LightGlue (the ``weights`` of ``conf``: ALIKED's or DISK's) from the exported ``.onnx`` files in
    ``<folder>/<weights>/``."""

    def __init__(self, folder: str | Path, conf: dict[str, Any], device: str = "cpu", threads: int | None = None,
                 backend: str = "onnx") -> None:
        key = str(conf.get("weights"))
        if key not in LIGHTGLUE_KEYS.values():
            raise WeightsError(f"the ONNX runtime has LightGlue for {', '.join(LIGHTGLUE_KEYS.values())} only, not "
                               f"{key}")
        self.files = {p.stem: p for p in exported_files(folder, key)}
        self.device, self.threads, self.backend = device, threads, backend
        self.filter_threshold = float(conf["filter_threshold"])
        self.depth_confidence = float(conf["depth_confidence"])
        self.width_confidence = float(conf["width_confidence"])
        self.pruning_min = PRUNING_MIN_KPTS["cuda" if on_gpu(device) else "cpu"]
        self.thresholds = [confidence_threshold(i) for i in range(LIGHTGLUE_LAYERS)]
        shas = {str(read_meta(p).get("source_sha256")) for p in self.files.values() if p.is_file()}
        if len(shas) > 1:
            raise WeightsError(f"the LightGlue ONNX files in {folder}/{key} come from different weights; "
                               "export them again with `wildnav models export`")
        self.weights_sha256 = shas.pop() if shas else ""
        self.encode = session(self.files["encode"], device, threads, backend)
        # a layer's session when a match first reaches it, its assignment head when a match first stops there:
        # loading all nine layers took 0.46 s of the time to the first fix, and the first photo often needs none
        # (the coarse window's fast path) or stops after a few (bench/RESULTS.md "runtime")
        # (their files are checked against the sha256 their export recorded now: a damaged one is refused before
        # the flight, not at its first deep match)
        for p in self.files.values():
            check_file(p)
        self._layers: dict[int, Any] = {}
        self._assign: dict[int, Any] = {}
        self.last_stop = 0  # layers run by the last match (diagnostics)

    def layer(self, i: int) -> Any:
        """The session of transformer layer ``i``."""
        if i not in self._layers:
            self._layers[i] = session(self.files[f"layer{i}"], self.device, self.threads, self.backend)
        return self._layers[i]

    def assign(self, layer: int) -> Any:
        """The log-assignment session after ``layer``."""
        if layer not in self._assign:
            self._assign[layer] = session(self.files[f"assign{layer}"], self.device, self.threads, self.backend)
        return self._assign[layer]

    def match(self, f0: Features, f1: Features) -> Matches:
        if len(f0) == 0 or len(f1) == 0:
            return Matches(np.zeros((0, 2), np.int64), np.zeros((0,), np.float32))
        m, n = len(f0), len(f1)
        desc, enc = [], []
        for f in (f0, f1):
            kn = normalize_keypoints(np.asarray(f.keypoints, np.float32), f.image_size)[None]
            d, e = self.encode.run(None, {"keypoints": kn, "descriptors": np.ascontiguousarray(
                f.descriptors, np.float32)[None]})  # fmt: skip
            desc.append(d)
            enc.append(e)
        ind = [np.arange(m), np.arange(n)]
        early, prune = self.depth_confidence > 0, self.width_confidence > 0
        i = 0
        for i in range(LIGHTGLUE_LAYERS):
            out = self.layer(i).run(None, {"desc0": desc[0], "desc1": desc[1], "enc0": enc[0], "enc1": enc[1]})
            desc = [out[0], out[1]]
            if i == LIGHTGLUE_LAYERS - 1:
                continue
            tokens, matchability = (out[2][0], out[3][0]), (out[4][0], out[5][0])
            if early:
                conf = np.concatenate(tokens)
                unconfident = np.float32((conf < self.thresholds[i]).sum()) / np.float32(m + n)
                if np.float32(1) - unconfident > np.float32(self.depth_confidence):
                    break
            if not prune:
                continue
            for side in (0, 1):
                if desc[side].shape[1] <= self.pruning_min:
                    continue
                keep = matchability[side] > np.float32(1 - self.width_confidence)
                if early:  # low-confidence points are never pruned
                    keep |= tokens[side] <= self.thresholds[i]
                sel = np.flatnonzero(keep)
                ind[side] = ind[side][sel]
                desc[side] = np.ascontiguousarray(desc[side][:, sel])
                enc[side] = np.ascontiguousarray(enc[side][..., sel, :])
        self.last_stop = i + 1
        if desc[0].shape[1] == 0 or desc[1].shape[1] == 0:
            return Matches(np.zeros((0, 2), np.int64), np.zeros((0,), np.float32))
        (scores,) = self.assign(i).run(None, {"desc0": desc[0], "desc1": desc[1]})
        pairs, mscores = filter_matches(scores[0], self.filter_threshold)
        idx = np.stack([ind[0][pairs[:, 0]], ind[1][pairs[:, 1]]], axis=1).astype(np.int64).reshape(-1, 2)
        return Matches(idx, mscores.astype(np.float32))
