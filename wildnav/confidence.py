"""Calibrated fix confidence: a logistic model of "the fix is within 50 m of the truth".

Inputs (:func:`confidence_features`): log RANSAC inliers, inlier ratio, the second-best disagreeing
hypothesis' inliers over the best's, and the absolute log footprint-scale error. (The ranking score was
tried and dropped: mutual-NN counts are comparable between the tiles of one photo, not between photos.)
The coefficients below were fitted by ``bench/fit_confidence.py`` on simulated views (inside and
outside the map, rotated, rescaled, tilted, photometrically changed) with :func:`fit_logistic`; the
intercept is then lowered until fixes with confidence >= 0.5 are wrong by > 50 m in under 1 % of the
development set (the result is recorded in bench/RESULTS.md).
"""

from __future__ import annotations

import math

import numpy as np

FEATURE_NAMES = ("log_inliers", "inlier_ratio", "second_ratio", "abs_log_scale_error")

# Fitted by bench/fit_confidence.py (see the module docstring), one model per matcher type (LightGlue's and
# the mutual-NN/ratio matcher's inlier statistics differ); weights follow FEATURE_NAMES.
MODELS: dict[str, tuple[tuple[float, ...], float]] = {
    # ALIKED + LightGlue, 534 dev views (seeds 5, 6, 8, 9, 10): 248 pass the checks, 247 confident, 0 of them
    # wrong by > 50 m (the previous model, fitted on 54 views: 248 confident, 1 wrong); held-out half: 1/124
    "lightglue": ((2.174, 3.382, -1.512, -0.997), -6.874),
    # SIFT + mutual NN, 150 dev views (seed 7): 88 pass the checks, all confident, 0 wrong by > 50 m
    "mnn": ((1.798, 0.341, -0.452, -1.049), -3.136),
}
COEFFICIENTS, INTERCEPT = MODELS["lightglue"]


def model_for(matcher_type: str) -> tuple[tuple[float, ...], float]:
    """(coefficients, intercept) of the confidence model of a matcher type (LightGlue's when unknown)."""
    return MODELS.get(matcher_type, MODELS["lightglue"])


def confidence_features(inliers: int, inlier_ratio: float, second_ratio: float, scale_error: float) -> np.ndarray:
    """The model's input vector for one hypothesis."""
    return np.array(
        [
            math.log1p(max(inliers, 0)),
            float(inlier_ratio),
            float(min(max(second_ratio, 0.0), 1.0)),
            abs(math.log(scale_error)) if scale_error > 0 and math.isfinite(scale_error) else 3.0,
        ]
    )


def confidence(features: np.ndarray, coefficients=COEFFICIENTS, intercept: float = INTERCEPT) -> float:
    """Probability in [0, 1] that the fix is within 50 m of the truth."""
    z = float(np.dot(np.asarray(coefficients, float), features) + intercept)
    return float(1.0 / (1.0 + math.exp(-max(min(z, 50.0), -50.0))))


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1.0, iterations: int = 50) -> tuple[np.ndarray, float]:
    """L2-regularised logistic regression by Newton's method; returns (weights, intercept)."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    a = np.column_stack([x, np.ones(len(x))])
    w = np.zeros(a.shape[1])
    reg = np.full(a.shape[1], l2)
    reg[-1] = 1e-6  # do not shrink the intercept
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(a @ w, -50, 50)))
        grad = a.T @ (p - y) + reg * w
        hess = (a * (p * (1 - p))[:, None]).T @ a + np.diag(reg)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    return w[:-1], float(w[-1])


def conservative_intercept(
    x: np.ndarray, wrong: np.ndarray, weights: np.ndarray, intercept: float, max_wrong_share: float = 0.01
) -> float:
    """Lower the intercept until confidence >= 0.5 selects a set with under ``max_wrong_share`` wrong fixes."""
    z = np.asarray(x, float) @ np.asarray(weights, float)
    wrong = np.asarray(wrong, bool)
    b = intercept
    for _ in range(400):
        sel = z + b >= 0
        if sel.sum() == 0 or wrong[sel].mean() < max_wrong_share:
            return b
        b -= 0.05
    return b
