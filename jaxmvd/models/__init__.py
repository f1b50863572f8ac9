"""Learned networks: RAFT optical flow (and the depth-refinement network)."""

from jaxmvd.models.raft import RAFT, flip_tta_flow, raft_large, raft_small

__all__ = ["RAFT", "flip_tta_flow", "raft_large", "raft_small"]
