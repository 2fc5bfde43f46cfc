"""OpenCV SIFT with RootSIFT descriptors: the classical baseline, no weights; mutual NN + ratio test."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wildnav.errors import InvalidInputError
from wildnav.features.extractor import Extractor, Matcher
from wildnav.features.matchers import make_matcher


class SiftExtractor(Extractor):
    """SIFT keypoints (pixel-centre frame from OpenCV) with 128-D (Root)SIFT descriptors."""

    descriptor_dim = 128

    def __init__(self, name: str, conf: dict[str, Any], device: str, weights: str | Path | None) -> None:
        if weights is not None:
            raise InvalidInputError("sift takes no weights file")
        super().__init__(name, conf, "cpu", None, "")
        self.sift = cv2.SIFT_create(
            nfeatures=int(conf["max_keypoints"]),
            nOctaveLayers=int(conf["n_octave_layers"]),
            contrastThreshold=float(conf["contrast_threshold"]),
            edgeThreshold=float(conf["edge_threshold"]),
            sigma=float(conf["sigma"]),
        )

    def _detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        kps, desc = self.sift.detectAndCompute(gray, None)
        if not kps or desc is None:
            return np.zeros((0, 2)), np.zeros((0,)), np.zeros((0, 128))
        xy = np.array([k.pt for k in kps], np.float64)
        scores = np.array([k.response for k in kps], np.float32)
        desc = desc.astype(np.float32)
        if self.conf["root_sift"]:
            desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
            desc = np.sqrt(desc)
        thr = float(self.conf["detection_threshold"])
        keep = scores > thr if thr > 0 else np.ones(len(scores), bool)
        return xy[keep], scores[keep], desc[keep]

    def _make_matcher(self) -> Matcher:
        return make_matcher(self.conf, self.device)
