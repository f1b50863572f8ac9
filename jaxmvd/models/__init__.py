"""Learned networks: RAFT optical flow, the depth-refinement network and a small normal net."""

from jaxmvd.models.drn import DRN
from jaxmvd.models.initialize import init_variables
from jaxmvd.models.raft import RAFT, flip_tta_flow, raft_large, raft_small

__all__ = ["DRN", "RAFT", "flip_tta_flow", "init_variables", "raft_large", "raft_small"]
