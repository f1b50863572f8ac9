"""Training states and jitted train steps."""

from jaxmvd.train.raft import RAFTTrainState, init_raft_state, make_raft_train_step, raft_optimizer

__all__ = ["RAFTTrainState", "init_raft_state", "make_raft_train_step", "raft_optimizer"]
