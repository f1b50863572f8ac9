"""Losses (pure, jit-able)."""

from jaxmvd.losses.flow import sequence_loss, triangulation_loss

__all__ = ["sequence_loss", "triangulation_loss"]
