"""Losses (pure, jit-able)."""

from jaxmvd.losses.depth import iteration_weights, refinement_loss
from jaxmvd.losses.flow import sequence_loss, triangulation_loss

__all__ = ["iteration_weights", "refinement_loss", "sequence_loss", "triangulation_loss"]
