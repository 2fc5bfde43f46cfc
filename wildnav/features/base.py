"""The feature contract: what every extractor returns and every matcher takes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Features:
    """Local features of one image.

    keypoints:   (N, 2) float32, pixel ``(x, y)`` in the ORIGINAL image frame (corner-origin).
    scores:      (N,) float32 detection scores.
    descriptors: (N, D) float32 (float16 allowed in caches), L2-normalised rows.
    image_size:  ``(width, height)`` of the original image.
    """

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    def strongest(self, limit: int, among: np.ndarray | None = None) -> np.ndarray:
        """Row indices of the ``limit`` highest-scoring keypoints (of the rows ``among``, default all), best first;
        equal scores keep their row order. Extraction stores features best first, so on them this is a prefix."""
        rows = np.arange(len(self)) if among is None else np.asarray(among)
        order = np.argsort(-np.asarray(self.scores[rows], np.float32), kind="stable")
        return rows[order[:limit]] if limit > 0 else rows[order]

    def subset(self, index: np.ndarray) -> Features:
        """The features at ``index`` (integer indices or a boolean mask), same image."""
        return Features(self.keypoints[index], self.scores[index], self.descriptors[index], self.image_size)

    @classmethod
    def empty(cls, image_size: tuple[int, int], dim: int) -> Features:
        """A valid feature set with no keypoints (a uniform field, water)."""
        return cls(np.zeros((0, 2), np.float32), np.zeros((0,), np.float32), np.zeros((0, dim), np.float32), image_size)


@dataclass(frozen=True)
class Matches:
    """Correspondences between two feature sets: ``indices[:, 0]`` into image 0, ``[:, 1]`` into image 1."""

    indices: np.ndarray  # (M, 2) int64
    scores: np.ndarray  # (M,) float32, higher is better

    def __len__(self) -> int:
        return int(self.indices.shape[0])
