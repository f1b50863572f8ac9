"""Depth accuracy metrics, exactly as the reference's evaluation (REFERENCE §6).

Host-side NumPy in float64: evaluation is not on the jit path and must not lose precision
when pooling millions of pixels.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

METRIC_KEYS = (
    "abs_rel", "sq_rel", "log_rmse", "irmse", "sc_inv", "mad", "rmse",
    "delta_1.05", "delta_1.10", "delta_1.25", "delta_1.25^2", "delta_1.25^3",
)
DELTA_THRESHOLDS = {
    "delta_1.05": 1.05, "delta_1.10": 1.10, "delta_1.25": 1.25,
    "delta_1.25^2": 1.25**2, "delta_1.25^3": 1.25**3,
}


def _as_batch(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 4 and x.shape[-1] == 1:
        x = x[..., 0]
    if x.ndim == 2:
        x = x[None]
    if x.ndim != 3:
        raise ValueError(f"{name} must be [H, W] or [B, H, W] (or with a trailing 1), got {x.shape}")
    return x


def pixel_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """All metrics over 1-D arrays of matched predicted / GT depths (metres, gt > 0).

    As the reference: no guard on non-positive predictions (they give NaN logs), i_rmse adds
    1e-4 to the prediction, deltas are strict and in percent, sc_inv has no lambda or x100.
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.size == 0:
        raise ValueError("no pixels to evaluate: the mask is empty")
    diff = gt - pred
    with np.errstate(divide="ignore", invalid="ignore"):
        log_diff = np.log(gt) - np.log(pred)
        ratio = np.maximum(gt / pred, pred / gt)
    out = {
        "abs_rel": np.mean(np.abs(diff) / gt),
        "sq_rel": np.mean(diff**2 / gt),
        "log_rmse": np.sqrt(np.mean(log_diff**2)),
        "irmse": np.sqrt(np.mean((1.0 / gt - 1.0 / (pred + 1e-4)) ** 2)),
        "sc_inv": np.sqrt(np.mean(log_diff**2) - np.mean(log_diff) ** 2),
        "mad": np.mean(np.abs(diff)),
        "rmse": np.sqrt(np.mean(diff**2)),
    }
    for key, threshold in DELTA_THRESHOLDS.items():
        out[key] = 100.0 * np.mean(ratio < threshold)
    return {k: float(out[k]) for k in METRIC_KEYS}


def depth_metrics(pred, gt, mask=None, average: str = "image") -> dict[str, float]:
    """Paper Table I metrics of predicted vs GT depth ([H, W] or [B, H, W], metres).

    mask: extra boolean mask, combined with gt > 0. average="image" computes each metric per
    image and averages over images (the reference default; images with an empty mask are
    skipped); average="pixel" pools every masked pixel of every image.
    """
    pred, gt = _as_batch(pred, "pred"), _as_batch(gt, "gt")
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ in shape")
    valid = gt > 0
    if mask is not None:
        mask = np.asarray(mask, dtype=bool).reshape(valid.shape)
        valid &= mask
    if not valid.any():
        raise ValueError("no pixel has valid ground truth under the mask")
    if average == "pixel":
        return pixel_metrics(pred[valid], gt[valid])
    if average != "image":
        raise ValueError(f"average must be 'image' or 'pixel', got {average!r}")
    per_image = [pixel_metrics(p[m], g[m]) for p, g, m in zip(pred, gt, valid) if m.any()]
    return {k: float(np.mean([m[k] for m in per_image])) for k in METRIC_KEYS}


def uncertainty_table(
    pred, gt, sigma, thresholds: Sequence[float], depth_range=(0.1, 10.0)
) -> list[dict[str, float]]:
    """Accuracy on the pixels whose predicted scale sigma (= e^u, metres) is below each threshold.

    As the reference's thresholded evaluation: mask lo < gt < hi and sigma < tau; metrics
    averaged per image; `valid_percent` is the share of the GT-valid pixels that are kept
    (pooled over images). Rows with no kept pixel report NaN metrics and 0 %.
    """
    pred, gt, sigma = _as_batch(pred, "pred"), _as_batch(gt, "gt"), _as_batch(sigma, "sigma")
    lo, hi = depth_range
    in_range = (gt > lo) & (gt < hi)
    total = in_range.sum()
    if total == 0:
        raise ValueError("no pixel has ground truth inside the depth range")
    rows = []
    for tau in thresholds:
        keep = in_range & (sigma < tau)
        row = {"threshold": float(tau), "valid_percent": 100.0 * keep.sum() / total}
        if keep.any():
            row.update(depth_metrics(pred, gt, keep, average="image"))
        else:
            row.update({k: float("nan") for k in METRIC_KEYS})
        rows.append(row)
    return rows
