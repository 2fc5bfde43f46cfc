"""The extractor interface, shared preprocessing, device/thread handling and the per-process model cache."""

from __future__ import annotations

import logging
import os
import sys
import threading
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wildnav.errors import InvalidInputError
from wildnav.features.base import Features, Matches
from wildnav.features.precision import extraction_precision, round_descriptors
from wildnav.features.registry import config_hash
from wildnav.procs import THREADS_ENV

log = logging.getLogger(__name__)

MODEL_LOCK = threading.RLock()  # guards the loaded models and their matchers (wildnav.features.loading)


def resolve_device(device: str = "cpu") -> str:
    """``cpu`` or ``cuda[:N]``; ``cuda`` without a usable GPU falls back to ``cpu`` with a warning."""
    device = (device or "cpu").lower()
    if device == "cpu":
        return "cpu"
    if not device.startswith("cuda"):
        raise InvalidInputError(f"device must be cpu or cuda, got {device!r}")
    import torch

    if not torch.cuda.is_available():
        log.warning("CUDA was requested but this torch build sees no CUDA device; falling back to CPU")
        return "cpu"
    return device


_REQUESTED_THREADS: list[int | None] = [None]  # the last count configure_threads set (ONNX Runtime sessions read it)


def configure_threads(threads: int | None = None, *, torch_threads: bool = True) -> int | None:
    """Set torch's and OpenCV's CPU thread counts from ``threads``, ``$WILDNAV_NUM_THREADS`` or the count an earlier
    call set; return it. ``torch_threads=False`` leaves torch alone unless it is already imported (the ONNX runtime
    keeps torch out of the process; its sessions take the returned count)."""
    if threads is None and (env := os.environ.get(THREADS_ENV)):
        try:
            threads = int(env)
        except ValueError:
            raise InvalidInputError(f"{THREADS_ENV} must be an integer, got {env!r}") from None
    if threads is None:
        threads = _REQUESTED_THREADS[0]
    if threads is None:
        return None
    if threads < 1:
        raise InvalidInputError(f"thread count must be >= 1, got {threads}")
    _REQUESTED_THREADS[0] = threads
    if torch_threads or "torch" in sys.modules:
        import torch

        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    return threads


MIN_IMAGE_PX = 16  # the smallest side an extractor takes


def check_image(image: np.ndarray) -> np.ndarray:
    """Validate an HxWx3 (or HxW) uint8 image; return it as a contiguous HxWx3 uint8 array."""
    if not isinstance(image, np.ndarray):
        raise InvalidInputError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] not in (3, 4) or image.dtype != np.uint8:
        raise InvalidInputError(f"image must be HxWx3 uint8 RGB, got shape {image.shape} dtype {image.dtype}")
    if image.shape[0] < MIN_IMAGE_PX or image.shape[1] < MIN_IMAGE_PX:
        raise InvalidInputError(f"image {image.shape[1]}x{image.shape[0]} is too small for feature extraction")
    return np.ascontiguousarray(image[:, :, :3])


def resize_for_model(image: np.ndarray, max_side: int) -> tuple[np.ndarray, float, float]:
    """Resize so the longer side is <= ``max_side``; return the image and the x, y scale original/resized."""
    h, w = image.shape[:2]
    if max_side <= 0 or max(h, w) <= max_side:
        return image, 1.0, 1.0
    s = max_side / max(h, w)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    small = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return small, w / nw, h / nh


class Matcher(ABC):
    """Matches two feature sets."""

    @abstractmethod
    def match(self, f0: Features, f1: Features) -> Matches:
        """Correspondences ``indices[:, 0]`` into ``f0``, ``[:, 1]`` into ``f1``."""


class Extractor(ABC):
    """A named, fully resolved local-feature configuration with its loaded model.

    ``extract`` returns keypoints in ORIGINAL image pixels, corner-origin (the centre of the top-left pixel is
    ``(0.5, 0.5)``, as in a raster's affine transform), sorted by decreasing score, with L2-normalised float32
    descriptors rounded to ``conf["descriptor_dtype"]`` so that a cache round-trip is bit-exact (int4
    configurations: to int8, see :func:`~wildnav.features.precision.extraction_precision`).
    """

    descriptor_dim: int = 128
    runtime: str = "torch"  # what runs its models: torch, or onnx (wildnav.features.aliked_onnx)

    def __init__(self, name: str, conf: dict[str, Any], device: str, weights_path: Path | None, weights_sha: str):
        self.name = name
        self.conf = conf
        self.device = device
        self.weights_path = weights_path
        self.weights_sha256 = weights_sha
        self.config_hash = config_hash(conf)
        self._matcher: Matcher | None = None

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, device={self.device!r}, hash={self.config_hash})"

    @abstractmethod
    def _detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Model-input image (HxWx3 uint8, already resized) -> keypoints (pixel-centre frame), scores, descriptors."""

    @abstractmethod
    def _make_matcher(self) -> Matcher:
        """Build this configuration's matcher."""

    def matcher(self) -> Matcher:
        """This configuration's matcher (built once)."""
        with MODEL_LOCK:
            if self._matcher is None:
                self._matcher = self._make_matcher()
            return self._matcher

    def extract(self, image: np.ndarray, mask: np.ndarray | None = None) -> Features:
        """Detect and describe ``image`` (HxWx3 uint8 RGB); ``mask`` (HxW, True = valid) drops nodata keypoints."""
        image = check_image(image)
        h, w = image.shape[:2]
        if mask is not None and mask.shape[:2] != (h, w):
            raise InvalidInputError(f"mask shape {mask.shape} does not match image {w}x{h}")
        if mask is not None and not mask.any():
            return Features.empty((w, h), self.descriptor_dim)
        small, sx, sy = resize_for_model(image, int(self.conf["max_side"]))
        kps, scores, desc = self._detect(small)
        kps = np.asarray(kps, np.float64).reshape(-1, 2)
        scores = np.asarray(scores, np.float32).reshape(-1)
        desc = np.asarray(desc, np.float32).reshape(len(kps), self.descriptor_dim)
        # pixel-centre frame of the model input -> corner-origin frame of the original image
        kps = np.stack([(kps[:, 0] + 0.5) * sx, (kps[:, 1] + 0.5) * sy], axis=1)
        kps = np.clip(kps, 0.0, [w - 1e-3, h - 1e-3])
        keep = np.isfinite(kps).all(1) & np.isfinite(desc).all(1)
        if mask is not None and len(kps):
            keep &= self._valid_at(mask, kps)
        kps, scores, desc = kps[keep], scores[keep], desc[keep]
        order = np.argsort(-scores, kind="stable")[: int(self.conf["max_keypoints"])]
        kps, scores, desc = kps[order], scores[order], desc[order]
        desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        desc = round_descriptors(desc, extraction_precision(self.conf["descriptor_dtype"]))
        return Features(kps.astype(np.float32), scores, np.ascontiguousarray(desc), (w, h))

    def _valid_at(self, mask: np.ndarray, kps: np.ndarray) -> np.ndarray:
        valid = mask.astype(bool)
        margin = int(self.conf["mask_margin"])
        if margin > 0 and not valid.all():
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))
            valid = cv2.erode(valid.astype(np.uint8), kernel, borderType=cv2.BORDER_REPLICATE).astype(bool)
        xi = np.clip(kps[:, 0].astype(int), 0, mask.shape[1] - 1)
        yi = np.clip(kps[:, 1].astype(int), 0, mask.shape[0] - 1)
        return valid[yi, xi]
