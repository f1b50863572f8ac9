"""Training states and jitted train steps."""

from jaxmvd.train.drn import DRNTrainState, drn_optimizer, init_drn_state, make_drn_train_step
from jaxmvd.train.raft import RAFTTrainState, init_raft_state, make_raft_train_step, raft_optimizer

__all__ = ["DRNTrainState", "RAFTTrainState", "drn_optimizer", "init_drn_state", "init_raft_state",
           "make_drn_train_step", "make_raft_train_step", "raft_optimizer"]
