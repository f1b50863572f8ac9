"""Evaluation pipelines: triangulation-only depth, the full model, tables and figures."""

from jaxmvd.evaluation.triangulation import (
    TriangulationResult,
    evaluate_triangulation,
    spearman,
    spread_keyframes,
)

__all__ = ["TriangulationResult", "evaluate_triangulation", "spearman", "spread_keyframes"]
