"""Losses (pure, jit-able)."""

from jaxmvd.losses.depth import iteration_weights, keyframe_scale_loss, refinement_loss
from jaxmvd.losses.flow import sequence_loss, triangulation_loss
from jaxmvd.losses.self_supervised import photometric_error, reprojection_loss, smoothness_loss

__all__ = ["iteration_weights", "keyframe_scale_loss", "photometric_error", "refinement_loss",
           "reprojection_loss", "sequence_loss", "smoothness_loss", "triangulation_loss"]
