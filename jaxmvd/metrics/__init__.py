"""Evaluation: depth accuracy (REFERENCE §6), uncertainty thresholds, sparsification/AUSE."""

from jaxmvd.metrics.depth import METRIC_KEYS, depth_metrics, pixel_metrics, uncertainty_table
from jaxmvd.metrics.uncertainty import kept_rmse, sparsification

__all__ = ["METRIC_KEYS", "depth_metrics", "kept_rmse", "pixel_metrics", "sparsification",
           "uncertainty_table"]
