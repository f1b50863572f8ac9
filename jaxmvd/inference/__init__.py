"""Inference on a user's sequences: loading trained checkpoints (`load`), the input checks
(`checks`), predicting a whole sequence into files (`predict`, `outputs`) and converting the
reference's PyTorch checkpoints (`convert`)."""

from jaxmvd.inference.load import EnsembleMismatch, Member, load_members, load_normal_network, load_trained

__all__ = ["EnsembleMismatch", "Member", "load_members", "load_normal_network", "load_trained"]
