"""Photometric and "other day" changes applied to simulated photos (seeded, deterministic).

A :class:`PhotometricParams` is drawn once per photo from a named level (``none``, ``mild``, ``strong``)
and a seed; :func:`apply_photometric` then changes exposure, contrast, gamma, white balance,
saturation and hue, adds cloud shadows and vignetting, blurs and adds sensor noise. The JPEG quality
is part of the parameters and is applied by the writer.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from wildnav.errors import InvalidInputError

LEVELS = ("none", "mild", "strong")

# level -> (exposure EV sd, contrast half-range, gamma half-range, white-balance sd, saturation half-range,
#           hue sd (deg), blur sigma range, noise sd range (DN), vignetting range, cloud probability,
#           JPEG quality range)
_RANGES: dict[str, dict[str, tuple[float, float] | float]] = {
    "none": {"ev": 0.0, "contrast": 0.0, "gamma": 0.0, "wb": 0.0, "sat": 0.0, "hue": 0.0, "blur": (0.0, 0.0),
             "noise": (0.0, 0.0), "vignette": (0.0, 0.0), "cloud": 0.0, "jpeg": (95, 95)},
    "mild": {"ev": 0.15, "contrast": 0.1, "gamma": 0.1, "wb": 0.03, "sat": 0.1, "hue": 2.0, "blur": (0.0, 0.6),
             "noise": (0.5, 2.5), "vignette": (0.05, 0.2), "cloud": 0.15, "jpeg": (85, 95)},
    "strong": {"ev": 0.45, "contrast": 0.3, "gamma": 0.3, "wb": 0.1, "sat": 0.35, "hue": 8.0, "blur": (0.3, 1.5),
               "noise": (2.0, 7.0), "vignette": (0.15, 0.45), "cloud": 0.7, "jpeg": (60, 85)},
}


@dataclass(frozen=True)
class PhotometricParams:
    """One photo's appearance change."""

    exposure_ev: float = 0.0
    contrast: float = 1.0
    gamma: float = 1.0
    wb_gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    saturation: float = 1.0
    hue_shift_deg: float = 0.0
    blur_sigma: float = 0.0
    noise_sd: float = 0.0
    vignetting: float = 0.0
    cloud_shadow: float = 0.0  # darkening strength of cloud shadows, 0 = none
    cloud_seed: int = 0
    noise_seed: int = 0
    jpeg_quality: int = 95

    def describe(self) -> dict[str, float | int | tuple[float, float, float]]:
        return asdict(self)


def draw_params(level: str, rng: np.random.Generator) -> PhotometricParams:
    """Random parameters for one photo at ``level`` (``none``, ``mild`` or ``strong``)."""
    if level not in _RANGES:
        raise InvalidInputError(f"photometric level must be one of {LEVELS}, got {level!r}")
    r = _RANGES[level]
    u = rng.uniform
    wb = tuple(float(np.exp(rng.normal(0, r["wb"]))) for _ in range(3)) if r["wb"] else (1.0, 1.0, 1.0)
    cloud = float(u(0.15, 0.45)) if rng.random() < float(r["cloud"]) else 0.0  # type: ignore[arg-type]
    return PhotometricParams(
        exposure_ev=float(rng.normal(0, r["ev"])),  # type: ignore[arg-type]
        contrast=float(1 + u(-r["contrast"], r["contrast"])),  # type: ignore[operator]
        gamma=float(1 + u(-r["gamma"], r["gamma"])),  # type: ignore[operator]
        wb_gains=wb,  # type: ignore[arg-type]
        saturation=float(1 + u(-r["sat"], r["sat"])),  # type: ignore[operator]
        hue_shift_deg=float(rng.normal(0, r["hue"])),  # type: ignore[arg-type]
        blur_sigma=float(u(*r["blur"])),  # type: ignore[misc]
        noise_sd=float(u(*r["noise"])),  # type: ignore[misc]
        vignetting=float(u(*r["vignette"])),  # type: ignore[misc]
        cloud_shadow=cloud,
        cloud_seed=int(rng.integers(1 << 31)),
        noise_seed=int(rng.integers(1 << 31)),
        jpeg_quality=round(u(*r["jpeg"])),  # type: ignore[misc]
    )


def _cloud_field(h: int, w: int, seed: int) -> np.ndarray:
    """Soft blobs in [0, 1]: low-frequency noise, thresholded and smoothed."""
    rng = np.random.default_rng(seed)
    coarse = rng.random((max(2, h // 96), max(2, w // 96))).astype(np.float32)
    sw, sh = max(8, w // 8), max(8, h // 8)
    small = cv2.resize(coarse, (sw, sh), interpolation=cv2.INTER_CUBIC)
    small = cv2.GaussianBlur(small, (0, 0), max(sh, sw) / 30)
    lo, hi = np.percentile(small, [55, 85])
    small = np.clip((small - lo) / max(hi - lo, 1e-6), 0, 1)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def apply_photometric(image: np.ndarray, p: PhotometricParams, valid: np.ndarray | None = None) -> np.ndarray:
    """Apply ``p`` to an RGB uint8 image (pixels outside ``valid`` stay black)."""
    x = image.astype(np.float32) / 255.0
    h, w = x.shape[:2]
    x = x * (np.float32(2.0**p.exposure_ev) * np.asarray(p.wb_gains, np.float32))
    np.clip(x, 0, 1, out=x)
    if p.gamma != 1.0:
        x = cv2.pow(x, p.gamma)
    mean = float(x.mean())
    x = np.clip((x - mean) * np.float32(p.contrast) + np.float32(mean), 0, 1)
    if p.saturation != 1.0 or p.hue_shift_deg != 0.0:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)  # float: H in [0, 360)
        hsv[..., 0] = (hsv[..., 0] + p.hue_shift_deg) % 360.0
        hsv[..., 1] = np.clip(hsv[..., 1] * p.saturation, 0, 1)
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if p.cloud_shadow > 0:
        x = x * (1 - np.float32(p.cloud_shadow) * _cloud_field(h, w, p.cloud_seed))[..., None]
    if p.vignetting > 0:
        xx = ((np.arange(w, dtype=np.float32) + 0.5 - w / 2) ** 2)[None, :]
        yy = ((np.arange(h, dtype=np.float32) + 0.5 - h / 2) ** 2)[:, None]
        r2 = (xx + yy) / np.float32((w / 2) ** 2 + (h / 2) ** 2)
        x = x * (1 - np.float32(p.vignetting) * r2)[..., None]
    if p.blur_sigma > 0.05:
        x = cv2.GaussianBlur(x, (0, 0), p.blur_sigma)
    x = x * np.float32(255.0)
    if p.noise_sd > 0:
        rng = np.random.default_rng(p.noise_seed)
        x += rng.standard_normal(x.shape, dtype=np.float32) * np.float32(p.noise_sd)
    out = np.clip(np.rint(x), 0, 255).astype(np.uint8)
    if valid is not None:
        out[~valid] = 0
    return out


def fraction_changed(level: str) -> float:
    """A rough scalar of how strong a level is (for reports)."""
    return {"none": 0.0, "mild": 0.5, "strong": 1.0}.get(level, math.nan)
