"""DISK on ONNX Runtime: the exported U-Net (:mod:`wildnav.features.onnx_export`) and, in numpy, kornia's
``heatmap_to_keypoints`` (strict maxima of the NMS window, strictly above the score threshold, the ``n`` strongest
with ties at the cut taken in raster order) and ``merge_with_descriptors`` (the dense descriptor at the keypoint's
pixel, L2-normalised). No torch, no kornia: the keypoints are the torch extractor's, the descriptors equal to float
rounding, so the photo side matches map caches made by torch DISK."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from wildnav.errors import WeightsError
from wildnav.features.aliked_onnx import strict_maxima
from wildnav.features.extractor import Extractor, Matcher
from wildnav.features.lightglue_onnx import OnnxLightGlueMatcher
from wildnav.features.onnx_models import DISK_WEIGHTS, check_source, exported_files, read_meta, session


def heatmap_keypoints(heatmap: np.ndarray, n: int | None, window: int, threshold: float,
                      ) -> tuple[np.ndarray, np.ndarray]:
    """kornia DISK ``heatmap_to_keypoints`` on one ``H x W`` heatmap (odd ``window``): raster indices of the kept
    maxima, in raster order, and their scores."""
    heatmap = np.ascontiguousarray(heatmap, np.float32)
    flat = heatmap.ravel()
    idx = np.flatnonzero((strict_maxima(heatmap, window // 2) & (heatmap > np.float32(threshold))).ravel())
    if n is not None and len(idx) > n:
        # the n strongest, ties in raster order (a stable sort of raster-ordered maxima), back in raster order
        idx = np.sort(idx[np.argsort(-flat[idx], kind="stable")[:n]])
    return idx, flat[idx]


def sample_descriptors(dense: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The ``(N, D)`` rows of the dense ``(1, D, H, W)`` descriptors at raster indices ``idx``, L2-normalised as
    ``F.normalize`` does (``eps`` 1e-12)."""
    d = dense.shape[1]
    rows = dense.reshape(d, -1)[:, idx].T
    norms = np.sqrt(np.einsum("nd,nd->n", rows, rows, dtype=np.float32))
    return np.ascontiguousarray(rows / np.maximum(norms, np.float32(1e-12))[:, None], np.float32)


class OnnxDiskExtractor(Extractor):
    """DISK keypoints and 128-D descriptors from the exported ``disk-depth.onnx`` in ``folder``."""

    descriptor_dim = 128
    runtime = "onnx"

    def __init__(self, name: str, conf: dict[str, Any], device: str, folder: str | Path,
                 threads: int | None = None, expected_sha256: str | None = None, backend: str = "onnx") -> None:
        if conf["grayscale"] or conf["checkpoint"] != "depth":
            raise WeightsError(f"configuration {name}: the ONNX runtime's DISK takes the depth checkpoint on colour "
                               "images only")
        (path,) = exported_files(folder, DISK_WEIGHTS)
        meta = read_meta(path) if path.is_file() else {}
        self.runtime = backend  # onnx (ONNX Runtime) or openvino
        self.dense = session(path, device, threads, backend)
        check_source(path, meta, expected_sha256)
        super().__init__(name, conf, device, path, str(meta.get("source_sha256", "")))
        self.folder, self.threads = Path(folder), threads
        self.n = int(conf["max_keypoints"]) or None
        self.window = 2 * int(conf["nms_radius"]) + 1

    def dense_map(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The U-Net on an ``H x W x 3`` uint8 image: the heatmap ``(1, 1, H, W)`` and the dense descriptors
        ``(1, 128, H, W)``, not normalised."""
        heat, desc = self.dense.run(None, {"image": np.ascontiguousarray(image, np.uint8)})
        return heat, desc

    def _detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        heat, dense = self.dense_map(image)
        w = heat.shape[3]
        idx, scores = heatmap_keypoints(heat[0, 0], self.n, self.window, float(self.conf["detection_threshold"]))
        kps = np.stack([idx % w, idx // w], axis=1).astype(np.float32)
        return kps, scores, sample_descriptors(dense, idx)

    def _make_matcher(self) -> Matcher:
        return OnnxLightGlueMatcher(self.folder, self.conf["matcher"], self.device, self.threads, self.runtime)
