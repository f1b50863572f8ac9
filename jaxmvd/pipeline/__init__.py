"""The pipeline: flow sources -> triangulation -> normals -> DRN inputs -> DRN, in one place.

Evaluation, training and the command line all call these.
"""

from jaxmvd.pipeline.baseline import WEIGHTINGS, choose_baseline, classical_baseline
from jaxmvd.pipeline.flow import FLOW_SOURCES, RaftFlow, compute_flows, dis_flow, gt_flows
from jaxmvd.pipeline.keyframe import (
    DEPTH_RANGE,
    check_gate,
    drn_inputs,
    keep_triangulation,
    make_ensemble_refiner,
    make_refiner,
    triangulate_sample,
    triangulation_error,
    triangulation_outputs,
    with_triangulation_outputs,
)
from jaxmvd.pipeline.normals import NORMAL_SOURCES, keyframe_normals

__all__ = [
    "DEPTH_RANGE",
    "FLOW_SOURCES",
    "NORMAL_SOURCES",
    "WEIGHTINGS",
    "RaftFlow",
    "check_gate",
    "choose_baseline",
    "classical_baseline",
    "compute_flows",
    "dis_flow",
    "drn_inputs",
    "gt_flows",
    "keep_triangulation",
    "keyframe_normals",
    "make_ensemble_refiner",
    "make_refiner",
    "triangulate_sample",
    "triangulation_error",
    "triangulation_outputs",
    "with_triangulation_outputs",
]
