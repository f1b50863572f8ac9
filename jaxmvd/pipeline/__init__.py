"""The pipeline: flow sources -> triangulation -> normals -> DRN inputs -> DRN, in one place.

Evaluation, training and the command line all call these.
"""

from jaxmvd.pipeline.baseline import WEIGHTINGS, choose_baseline, classical_baseline
from jaxmvd.pipeline.flow import FLOW_SOURCES, RaftFlow, compute_flows, dis_flow, gt_flows
from jaxmvd.pipeline.keyframe import (
    DEPTH_RANGE,
    RELATIVE_DEPTH_RANGE,
    check_gate,
    drn_inputs,
    inference_outputs,
    is_scale_free,
    keep_triangulation,
    make_ensemble_refiner,
    make_keyframe_predictor,
    make_refiner,
    post_settings,
    triangulate_keyframe,
    triangulate_sample,
    triangulation_error,
)
from jaxmvd.pipeline.normals import NORMAL_SOURCES, keyframe_normals

__all__ = [
    "DEPTH_RANGE",
    "FLOW_SOURCES",
    "NORMAL_SOURCES",
    "RELATIVE_DEPTH_RANGE",
    "WEIGHTINGS",
    "RaftFlow",
    "check_gate",
    "choose_baseline",
    "classical_baseline",
    "compute_flows",
    "dis_flow",
    "drn_inputs",
    "inference_outputs",
    "is_scale_free",
    "gt_flows",
    "keep_triangulation",
    "keyframe_normals",
    "make_ensemble_refiner",
    "make_keyframe_predictor",
    "make_refiner",
    "post_settings",
    "triangulate_keyframe",
    "triangulate_sample",
    "triangulation_error",
]
