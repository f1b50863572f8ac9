"""Evaluation pipelines (triangulation-only depth; later the full model)."""

from jaxmvd.evaluation.triangulation import (
    FLOW_SOURCES,
    TriangulationResult,
    dis_flow,
    evaluate_triangulation,
    flows_for,
    spearman,
    spread_keyframes,
)

__all__ = [
    "FLOW_SOURCES",
    "TriangulationResult",
    "dis_flow",
    "evaluate_triangulation",
    "flows_for",
    "spearman",
    "spread_keyframes",
]
