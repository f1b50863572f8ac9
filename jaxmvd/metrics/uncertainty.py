"""Sparsification curves and AUSE: does the predicted uncertainty rank the errors?"""

from __future__ import annotations

import numpy as np

_ERRORS = {
    "rmse": lambda e2, ae, rel: np.sqrt(np.mean(e2)),
    "mad": lambda e2, ae, rel: np.mean(ae),
    "abs_rel": lambda e2, ae, rel: np.mean(rel),
}


def _curve(order, e2, ae, rel, fractions, metric):
    """Error of the pixels that remain after removing the first `fraction` of `order`: means of
    suffixes of the sorted errors, from one reversed cumulative sum (millions of pooled pixels)."""
    n = len(order)
    x = {"rmse": e2, "mad": ae, "abs_rel": rel}[metric][order]
    suffix = np.append(np.cumsum(x[::-1])[::-1], 0.0)  # suffix[k] = sum of x[k:]
    starts = np.round(np.asarray(fractions) * n).astype(np.int64)  # as int(round()): half to even
    with np.errstate(invalid="ignore", divide="ignore"):  # nothing left (fraction 1): NaN, as np.mean
        means = suffix[starts] / (n - starts)
    return np.sqrt(means) if metric == "rmse" else means


def sparsification(pred, gt, sigma, mask=None, fractions=None, metric: str = "rmse") -> dict:
    """Sparsification curve of `metric` when removing the most uncertain pixels first.

    pred, gt, sigma: same shape (any), metres; sigma is any monotone uncertainty (e.g. e^u).
    Pixels with gt > 0 (and `mask`) are pooled. Returns fractions removed, the curve, the oracle
    curve (removing the largest true errors first), both normalised by the error at 0 removal,
    and AUSE: the area between them (trapezoid rule over the fractions). Ties in sigma are
    broken by pixel order (stable sort), so the result is deterministic.
    """
    if metric not in _ERRORS:
        raise ValueError(f"metric must be one of {sorted(_ERRORS)}, got {metric!r}")
    pred, gt, sigma = (np.asarray(x, np.float64).ravel() for x in (pred, gt, sigma))
    if not pred.shape == gt.shape == sigma.shape:
        raise ValueError(f"pred {pred.shape}, gt {gt.shape} and sigma {sigma.shape} differ")
    valid = gt > 0
    if mask is not None:
        valid &= np.asarray(mask, bool).ravel()
    if not valid.any():
        raise ValueError("no pixel has valid ground truth under the mask")
    pred, gt, sigma = pred[valid], gt[valid], sigma[valid]
    if fractions is None:
        fractions = np.linspace(0.0, 0.99, 100)
    fractions = np.asarray(fractions, np.float64)
    ae = np.abs(pred - gt)
    e2, rel = ae**2, ae / gt
    curve = _curve(np.argsort(-sigma, kind="stable"), e2, ae, rel, fractions, metric)
    oracle = _curve(np.argsort(-ae, kind="stable"), e2, ae, rel, fractions, metric)
    scale = _ERRORS[metric](e2, ae, rel)
    # Guard: a perfect prediction (zero error) has nothing to normalise by.
    scale = scale if scale > 0 else 1.0
    curve, oracle = curve / scale, oracle / scale
    return {
        "fractions": fractions,
        "curve": curve,
        "oracle": oracle,
        "ause": float(np.trapezoid(curve - oracle, fractions)),
    }


def kept_rmse(err: np.ndarray, rank: np.ndarray, kept=(100, 95, 90, 80, 70)) -> dict[str, float]:
    """{str(p): RMSE of the p % of pixels with the lowest `rank`} for p in `kept` (pooled pixels;
    ties broken by pixel order)."""
    err, order = np.asarray(err, np.float64), np.argsort(rank, kind="stable")
    out = {}
    for p in kept:
        keep = order[: max(int(round(p / 100 * len(order))), 1)]
        out[str(p)] = float(np.sqrt(np.mean(np.square(err[keep]))))
    return out


# --- calibration: does sigma mean what a Laplace scale means? ------------------------------------

COVERAGE_LEVELS = (50, 80, 90)  # % of a Laplace distribution's mass inside its interval


def _errors_and_scales(err, sigma) -> tuple[np.ndarray, np.ndarray]:
    err, sigma = np.abs(np.asarray(err, np.float64)).ravel(), np.asarray(sigma, np.float64).ravel()
    if err.shape != sigma.shape or not err.size:
        raise ValueError(f"errors {err.shape} and sigmas {sigma.shape} must be equal, non-empty")
    # Guard: exp of a float32 log-scale can underflow to 0; a zero scale would give inf NLL.
    return err, np.maximum(sigma, np.finfo(np.float32).tiny)


def laplace_coverage(err, sigma, levels=COVERAGE_LEVELS) -> dict[str, float]:
    """{str(p): % of pixels whose |error| lies inside the central p % interval of Laplace(0, sigma)},
    i.e. |e| <= sigma ln(1 / (1 - p)); a calibrated sigma gives p."""
    err, sigma = _errors_and_scales(err, sigma)
    return {str(p): float(100.0 * np.mean(err <= sigma * np.log(1.0 / (1.0 - p / 100.0)))) for p in levels}


def laplace_nll(err, sigma) -> float:
    """Mean negative log-likelihood (nats per pixel) of the errors under Laplace(0, sigma)."""
    err, sigma = _errors_and_scales(err, sigma)
    return float(np.mean(np.log(2.0 * sigma) + err / sigma))


def fit_sigma_scale(err, sigma) -> float:
    """The factor s minimising the Laplace NLL of the errors under s * sigma: closed form,
    d/ds mean(log 2 s sigma + |e| / (s sigma)) = 0  =>  s = mean(|e| / sigma)."""
    err, sigma = _errors_and_scales(err, sigma)
    return float(np.mean(err / sigma))


def reliability(err, sigma, expected=None) -> dict[str, list[float]]:
    """Expected vs observed coverage (%) of the Laplace intervals, for a reliability diagram."""
    expected = np.linspace(5.0, 95.0, 19) if expected is None else np.asarray(expected, np.float64)
    observed = laplace_coverage(err, sigma, tuple(expected))
    return {"expected": [float(p) for p in expected], "observed": list(observed.values())}
