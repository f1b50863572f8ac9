"""Losses (pure, jit-able)."""

from jaxmvd.losses.depth import iteration_weights, keyframe_scale_loss, refinement_loss
from jaxmvd.losses.flow import sequence_loss, triangulation_loss

__all__ = ["iteration_weights", "keyframe_scale_loss", "refinement_loss", "sequence_loss",
           "triangulation_loss"]
