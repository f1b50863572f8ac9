"""The classical baseline: triangulated depth post-processed without learning.

A confidence-weighted median filter over a square window: every pixel (with or without a
triangulated depth, so holes are filled by the same filter) takes the weighted median of the
triangulated depths in its window. It is what "refined beats triangulated" has to beat so that
the gain is not just smoothing. Its window and weighting are chosen on training frames
(`choose_baseline`).
"""

from __future__ import annotations

import numpy as np

from jaxmvd.metrics import depth_metrics

WEIGHTINGS = ("uniform", "inverse_residual", "sqrt_hessian")
# Residuals are in metres: 1 mm keeps the inverse finite at a perfect (zero-residual) fit.
RESIDUAL_FLOOR = 1e-3


def confidence_weights(tri_depth, residual, sqrt_hessian, weighting: str) -> np.ndarray:
    """Per-pixel weights (0 where there is no triangulated depth)."""
    valid = tri_depth > 0
    if weighting == "uniform":
        w = np.ones_like(tri_depth)
    elif weighting == "inverse_residual":
        w = 1.0 / (residual + RESIDUAL_FLOOR)
    elif weighting == "sqrt_hessian":
        w = sqrt_hessian
    else:
        raise ValueError(f"unknown weighting {weighting!r}; use one of {WEIGHTINGS}")
    return np.where(valid, w, 0.0).astype(np.float32)


def _windows(x: np.ndarray, window: int) -> np.ndarray:
    """[H * W, window**2]: every pixel's window x window neighbourhood (zero-padded), row-major,
    one pixel's values contiguous (sorting along the last axis is several times faster than
    along a leading one)."""
    r = window // 2
    height, width = x.shape
    views = np.lib.stride_tricks.sliding_window_view(np.pad(x, r), (window, window))
    return views.reshape(height * width, window * window)


def _sorted_windows(depth: np.ndarray, window: int):
    """(values sorted along the last axis, their order) of every pixel's neighbourhood."""
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be odd and positive, got {window}")
    values = _windows(depth, window)
    order = np.argsort(values, axis=-1, kind="stable")
    return np.take_along_axis(values, order, axis=-1), order


def _weighted_median(sorted_values, order, weight: np.ndarray, window: int) -> np.ndarray:
    weights = np.take_along_axis(_windows(weight, window), order, axis=-1)
    cum = np.cumsum(weights, axis=-1)
    total = cum[:, -1]
    # The first sorted value whose cumulative weight reaches half the total.
    first = np.argmax(cum >= 0.5 * total[:, None], axis=-1)
    out = sorted_values[np.arange(len(first)), first]
    return np.where(total > 0, out, 0.0).astype(np.float32).reshape(weight.shape)


def weighted_median_filter(depth: np.ndarray, weight: np.ndarray, window: int) -> np.ndarray:
    """Weighted median of `depth` [H, W] over a window x window neighbourhood (zero-weight
    pixels ignored); 0 where a window holds no weight."""
    return _weighted_median(*_sorted_windows(depth, window), weight, window)


def classical_baseline(tri_depth, residual, sqrt_hessian, window: int = 7,
                       weighting: str = "inverse_residual") -> np.ndarray:
    """The baseline depth [..., H, W] of triangulations [..., H, W]."""
    arrays = [np.asarray(x, np.float32) for x in (tri_depth, residual, sqrt_hessian)]
    flat = [x.reshape((-1,) + x.shape[-2:]) for x in arrays]
    out = [weighted_median_filter(d, confidence_weights(d, r, h, weighting), window)
           for d, r, h in zip(*flat)]
    tri_depth = arrays[0]
    return np.stack(out).reshape(tri_depth.shape)


def choose_baseline(tri_depth, residual, sqrt_hessian, gt_depth, windows=(3, 5, 7, 11),
                    weightings=WEIGHTINGS) -> dict:
    """The (window, weighting) with the lowest RMSE on the given (training) frames, over every
    pixel with GT depth; returns {"window", "weighting", "rmse", "scores"}."""
    preds = {}
    for i in range(len(tri_depth)):
        for window in windows:
            stack = _sorted_windows(tri_depth[i], window)  # shared by the weightings
            for weighting in weightings:
                w = confidence_weights(tri_depth[i], residual[i], sqrt_hessian[i], weighting)
                preds.setdefault(f"{window}/{weighting}", []).append(_weighted_median(*stack, w, window))
    scores = {}
    for key, pred in preds.items():
        pred = np.stack(pred)
        scores[key] = depth_metrics(pred, gt_depth, (pred > 0) & (gt_depth > 0))["rmse"]
    best = min(scores, key=scores.get)
    window, weighting = best.split("/")
    return {"window": int(window), "weighting": weighting, "rmse": scores[best], "scores": scores}
