"""Evaluation: depth accuracy (REFERENCE §6), uncertainty thresholds, sparsification/AUSE, calibration."""

from jaxmvd.metrics.depth import METRIC_KEYS, depth_metrics, pixel_metrics, uncertainty_table
from jaxmvd.metrics.uncertainty import (
    COVERAGE_LEVELS,
    fit_sigma_scale,
    kept_rmse,
    laplace_coverage,
    laplace_nll,
    reliability,
    sparsification,
)

__all__ = ["COVERAGE_LEVELS", "METRIC_KEYS", "depth_metrics", "fit_sigma_scale", "kept_rmse",
           "laplace_coverage", "laplace_nll", "pixel_metrics", "reliability", "sparsification",
           "uncertainty_table"]
