"""ALIKED on ONNX Runtime: the exported dense network and descriptor head (:mod:`wildnav.features.onnx_export`),
with kornia's keypoint detection (``DKD``: strict-maximum NMS, threshold, soft-argmax refinement) in numpy between
them. No torch, no kornia: the keypoints and descriptors equal the torch extractor's to float rounding, so the
photo side matches map caches made by torch ALIKED."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from wildnav.errors import WeightsError
from wildnav.features.extractor import Extractor, Matcher
from wildnav.features.lightglue_onnx import OnnxLightGlueMatcher
from wildnav.features.onnx_models import check_source, exported_files, read_meta, session

TEMPERATURE = np.float32(0.1)  # DKD's soft-argmax temperature


def strict_maxima(score: np.ndarray, radius: int) -> np.ndarray:
    """Positions strictly greater than every other value of their ``2 radius + 1`` window, none within ``radius``
    of the border (kornia ``nms2d(mask_only=True)`` plus DKD's border removal)."""
    h, w = score.shape
    k = 2 * radius + 1
    padded = np.pad(score, radius, constant_values=-np.inf)
    neighbours = np.full_like(score, -np.inf)
    for dy in range(k):
        for dx in range(k):
            if dy != radius or dx != radius:
                np.maximum(neighbours, padded[dy : dy + h, dx : dx + w], out=neighbours)
    is_max = score > neighbours
    if radius > 0:
        is_max[:radius], is_max[-radius:], is_max[:, :radius], is_max[:, -radius:] = False, False, False, False
    return is_max


def bilinear(score: np.ndarray, kn: np.ndarray) -> np.ndarray:
    """``grid_sample(score, kn, bilinear, align_corners=True, zeros)`` at normalised ``(x, y)`` points ``kn``."""
    h, w = score.shape
    x = (kn[:, 0] + np.float32(1)) / np.float32(2) * np.float32(w - 1)
    y = (kn[:, 1] + np.float32(1)) / np.float32(2) * np.float32(h - 1)
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0i, y0i = x0.astype(np.int64), y0.astype(np.int64)

    def at(yy: np.ndarray, xx: np.ndarray) -> np.ndarray:
        ok = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
        return np.where(ok, score[np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)], np.float32(0))

    one = np.float32(1)
    return ((one - fx) * (one - fy) * at(y0i, x0i) + fx * (one - fy) * at(y0i, x0i + 1)
            + (one - fx) * fy * at(y0i + 1, x0i) + fx * fy * at(y0i + 1, x0i + 1)).astype(np.float32)  # fmt: skip


def detect(score: np.ndarray, radius: int, top_k: int, threshold: float, n_limit: int,
           ) -> tuple[np.ndarray, np.ndarray]:
    """kornia's DKD on one ``H x W`` score map: normalised ``[-1, 1]`` keypoints ``(N, 2)`` and their scores."""
    score = np.ascontiguousarray(score, np.float32)
    h, w = score.shape
    is_max = strict_maxima(score, radius)
    flat = score.ravel()
    if top_k > 0:
        cand = np.where(is_max.ravel(), flat, -np.inf)
        order = np.argsort(-cand, kind="stable")[: min(top_k, h * w)]
        indices = order[cand[order] > -np.inf]
    else:
        masks = is_max & (score > flat.mean(dtype=np.float32))
        if threshold > 0:
            above = is_max & (score > np.float32(threshold))
            if above.any():
                masks = above
        indices = np.flatnonzero(masks)
        if len(indices) > n_limit:
            indices = indices[np.argsort(-flat[indices], kind="stable")[:n_limit]]
    ys, xs = indices // w, indices % w
    offs = np.arange(-radius, radius + 1)
    patch = score[ys[:, None, None] + offs[None, :, None], xs[:, None, None] + offs[None, None, :]]
    patch = patch.reshape(len(indices), -1)
    grid = np.linspace(-radius, radius, 2 * radius + 1, dtype=np.float32)
    hw_grid = np.stack(np.meshgrid(grid, grid, indexing="ij")).reshape(2, -1).T[:, [1, 0]]
    x_exp = np.exp((patch - patch.max(axis=1, keepdims=True)) / TEMPERATURE)
    residual = (x_exp @ hw_grid) / x_exp.sum(axis=1, keepdims=True)
    kp = np.stack([xs, ys], axis=1).astype(np.float32) + residual
    wh = np.array([w - 1, h - 1], np.float32)
    kn = (kp / wh * np.float32(2) - np.float32(1)).astype(np.float32)
    return kn, bilinear(score, kn)


class OnnxAlikedExtractor(Extractor):
    """ALIKED keypoints and 128-D descriptors from the exported ``.onnx`` files in ``folder``."""

    descriptor_dim = 128
    runtime = "onnx"

    def __init__(self, name: str, conf: dict[str, Any], device: str, folder: str | Path,
                 threads: int | None = None, expected_sha256: str | None = None, backend: str = "onnx") -> None:
        if conf["grayscale"]:
            raise WeightsError(f"configuration {name}: the ONNX runtime's ALIKED takes colour images only")
        dense_path, head_path = exported_files(folder, conf["variant"])
        metas = [read_meta(p) if p.is_file() else {} for p in (dense_path, head_path)]
        self.runtime = backend  # onnx (ONNX Runtime) or openvino
        self.dense = session(dense_path, device, threads, backend)
        self.head = session(head_path, device, threads, backend)
        for p, meta in zip((dense_path, head_path), metas, strict=True):
            check_source(p, meta, expected_sha256)
        sha = str(metas[0].get("source_sha256", ""))
        if metas[1].get("source_sha256") != sha:
            raise WeightsError(f"ONNX models {dense_path.name} and {head_path.name} were exported from different "
                               "weights; export them again with `wildnav models export`")
        super().__init__(name, conf, device, dense_path, sha)
        self.folder, self.threads = Path(folder), threads
        threshold = float(conf["detection_threshold"])
        self.top_k = -1 if threshold > 0 else int(conf["max_keypoints"])
        self.n_limit = int(conf["max_keypoints"]) if int(conf["max_keypoints"]) > 0 else 20000

    def dense_map(self, image: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """The network on an ``H x W x 3`` uint8 image: the score map ``(H, W)`` and the feature map's four branches
        (``(1, 32, h_i, w_i)``, padded; the head reads the feature map from them)."""
        smap, *branches = self.dense.run(None, {"image": np.ascontiguousarray(image, np.uint8)})
        return smap, branches

    def _detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h, w = image.shape[:2]
        smap4, branches = self.dense_map(image)
        smap = smap4[0, 0]
        kn, scores = detect(smap, int(self.conf["nms_radius"]), self.top_k, float(self.conf["detection_threshold"]),
                            self.n_limit)  # fmt: skip
        if len(kn):
            feeds = {"score_map": smap4, "keypoints": kn, **{f"b{i + 1}": b for i, b in enumerate(branches)}}
            (desc,) = self.head.run(None, feeds)
        else:
            desc = np.zeros((0, self.descriptor_dim), np.float32)
        wh = np.array([w - 1, h - 1], np.float32)
        kps = wh * (kn + np.float32(1)) / np.float32(2)
        threshold = float(self.conf["detection_threshold"])
        if threshold > 0:  # as the torch extractor: a featureless tile stays empty
            keep = scores > np.float32(threshold)
            kps, scores, desc = kps[keep], scores[keep], desc[keep]
        return kps, scores, desc

    def _make_matcher(self) -> Matcher:
        m = self.conf["matcher"]
        return OnnxLightGlueMatcher(self.folder, m, self.device, self.threads, self.runtime)
