"""SuperPoint (DeTone, Malisiewicz, Rabinovich 2018), written for wildnav from the published architecture.

It loads the standard ``superpoint_v1.pth`` layout: a shared VGG-style encoder ``conv1a..conv4b`` (3x3, ReLU,
three 2x2 max-pools: 1/8 resolution), a detector head ``convPa`` (3x3, 256) + ``convPb`` (1x1, 65: one channel per
pixel of an 8x8 cell plus a "no keypoint" dustbin) and a descriptor head ``convDa`` (3x3, 256) + ``convDb``
(1x1, 256). The official weights carry Magic Leap's NON-COMMERCIAL licence: wildnav ships none and defaults to
ALIKED; see ``wildnav models fetch superpoint``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from wildnav.features.aliked import image_tensor
from wildnav.features.extractor import Extractor, Matcher
from wildnav.features.matchers import load_checkpoint, load_into, make_matcher
from wildnav.features.weights import require_weights, weights_sha256

CELL = 8


def nms(scores: torch.Tensor, radius: int) -> torch.Tensor:
    """Keep local maxima of ``scores`` (B, H, W) in a ``2*radius+1`` window; others become 0.

    Iterative max-pool suppression: maxima suppress their window, then positions that become maxima once the
    suppressed area is ignored are added back (two rounds), so a strong peak never hides a separate weaker one.
    """
    if radius <= 0:
        return scores

    def max_pool(x: torch.Tensor) -> torch.Tensor:
        return F.max_pool2d(x[:, None], kernel_size=2 * radius + 1, stride=1, padding=radius)[:, 0]

    zeros = torch.zeros_like(scores)
    is_max = scores == max_pool(scores)
    for _ in range(2):
        suppressed = max_pool(is_max.float()) > 0
        remaining = torch.where(suppressed, zeros, scores)
        new_max = remaining == max_pool(remaining)
        is_max = is_max | (new_max & ~suppressed)
    return torch.where(is_max, scores, zeros)


def remove_borders(keypoints: torch.Tensor, scores: torch.Tensor, border: int, height: int, width: int):
    """Drop keypoints (N, 2) ``(y, x)`` closer than ``border`` pixels to the image edge."""
    keep_y = (keypoints[:, 0] >= border) & (keypoints[:, 0] < height - border)
    keep_x = (keypoints[:, 1] >= border) & (keypoints[:, 1] < width - border)
    keep = keep_y & keep_x
    return keypoints[keep], scores[keep]


def sample_descriptors(keypoints_xy: torch.Tensor, dense: torch.Tensor, cell: int = CELL) -> torch.Tensor:
    """Bilinearly sample the 1/``cell`` dense descriptors (1, D, h, w) at pixel-centre ``(x, y)``; L2-normalise.

    A pixel ``p`` of the input lies at ``(p + 0.5) / cell - 0.5`` in the coarse map's pixel-centre frame.
    """
    _, d, h, w = dense.shape
    if keypoints_xy.shape[0] == 0:
        return dense.new_zeros((0, d))
    coarse = (keypoints_xy + 0.5) / cell - 0.5
    size = torch.tensor([w, h], dtype=coarse.dtype, device=coarse.device)
    grid = ((coarse + 0.5) / size * 2 - 1)[None, None]  # align_corners=False: -1/+1 are the outer pixel edges
    desc = F.grid_sample(dense, grid.to(dense.dtype), mode="bilinear", align_corners=False, padding_mode="border")
    return F.normalize(desc[0, :, 0].t(), p=2, dim=1)


class SuperPointNet(nn.Module):
    """The SuperPoint network with the parameter names of ``superpoint_v1.pth``."""

    def __init__(self) -> None:
        super().__init__()
        c1, c2, c3, c4, c5, d = 64, 64, 128, 128, 256, 256
        self.conv1a = nn.Conv2d(1, c1, 3, 1, 1)
        self.conv1b = nn.Conv2d(c1, c1, 3, 1, 1)
        self.conv2a = nn.Conv2d(c1, c2, 3, 1, 1)
        self.conv2b = nn.Conv2d(c2, c2, 3, 1, 1)
        self.conv3a = nn.Conv2d(c2, c3, 3, 1, 1)
        self.conv3b = nn.Conv2d(c3, c3, 3, 1, 1)
        self.conv4a = nn.Conv2d(c3, c4, 3, 1, 1)
        self.conv4b = nn.Conv2d(c4, c4, 3, 1, 1)
        self.convPa = nn.Conv2d(c4, c5, 3, 1, 1)
        self.convPb = nn.Conv2d(c5, CELL * CELL + 1, 1, 1, 0)
        self.convDa = nn.Conv2d(c4, c5, 3, 1, 1)
        self.convDb = nn.Conv2d(c5, d, 1, 1, 0)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 1, H, W) in [0, 1], sides multiples of 8 -> (scores (B, H, W), descriptors (B, 256, H/8, W/8))."""
        x = image
        for a, b, pool in (
            (self.conv1a, self.conv1b, True),
            (self.conv2a, self.conv2b, True),
            (self.conv3a, self.conv3b, True),
            (self.conv4a, self.conv4b, False),
        ):
            x = F.relu(b(F.relu(a(x))))
            if pool:
                x = F.max_pool2d(x, 2, 2)
        logits = self.convPb(F.relu(self.convPa(x)))
        prob = F.softmax(logits, dim=1)[:, :-1]  # drop the dustbin
        bsz, _, h, w = prob.shape
        scores = prob.reshape(bsz, CELL, CELL, h, w).permute(0, 3, 1, 4, 2).reshape(bsz, h * CELL, w * CELL)
        desc = F.normalize(self.convDb(F.relu(self.convDa(x))), p=2, dim=1)
        return scores, desc


def detect_and_describe(
    net: SuperPointNet, gray: torch.Tensor, *, threshold: float, nms_radius: int, border: int, max_keypoints: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Keypoints (N, 2) ``(x, y)`` pixel centres, scores (N,), descriptors (N, 256) of a (1, 1, H, W) image."""
    _, _, h, w = gray.shape
    ph, pw = (-h) % CELL, (-w) % CELL
    padded = F.pad(gray, (0, pw, 0, ph), mode="replicate") if ph or pw else gray
    dense, desc = net(padded)
    dense = nms(dense[:, :h, :w], nms_radius)[0]
    yx = torch.nonzero(dense > threshold)
    scores = dense[yx[:, 0], yx[:, 1]]
    yx, scores = remove_borders(yx, scores, border, h, w)
    if 0 < max_keypoints < len(scores):
        scores, idx = torch.topk(scores, max_keypoints)
        yx = yx[idx]
    xy = yx.flip(1).to(gray.dtype)
    return xy, scores, sample_descriptors(xy, desc)


class SuperPointExtractor(Extractor):
    """SuperPoint keypoints and 256-D descriptors; LightGlue when its SuperPoint weights are present, else MNN."""

    descriptor_dim = 256

    def __init__(self, name: str, conf: dict[str, Any], device: str, weights: str | Path | None) -> None:
        path = require_weights("superpoint", weights)
        super().__init__(name, conf, device, path, weights_sha256(path))
        net = SuperPointNet()
        load_into(net, load_checkpoint(path), path)
        self.model = net.eval().to(torch.device(device))

    def _detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        with torch.inference_mode():
            xy, scores, desc = detect_and_describe(
                self.model,
                image_tensor(image, self.device, grayscale=True),
                threshold=float(self.conf["detection_threshold"]),
                nms_radius=int(self.conf["nms_radius"]),
                border=int(self.conf["remove_borders"]),
                max_keypoints=int(self.conf["max_keypoints"]),
            )
        return xy.cpu().numpy(), scores.cpu().numpy(), desc.float().cpu().numpy()

    def _make_matcher(self) -> Matcher:
        return make_matcher(self.conf, self.device)
