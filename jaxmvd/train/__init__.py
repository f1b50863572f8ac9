"""Training: one train state and step factory (`core`), each network's loss function, the loop."""

from jaxmvd.train.core import (
    NonFiniteError,
    TrainState,
    check_finite,
    create_train_state,
    loss_gradient,
    make_train_step,
    replicate,
    shard,
    unreplicate,
    variables_of,
)
from jaxmvd.train.drn import drn_loss_fn, drn_optimizer, make_drn_train_step
from jaxmvd.train.normals import normal_loss_fn
from jaxmvd.train.raft import make_raft_train_step, raft_loss_fn, raft_optimizer

__all__ = [
    "NonFiniteError",
    "TrainState",
    "check_finite",
    "create_train_state",
    "drn_loss_fn",
    "drn_optimizer",
    "loss_gradient",
    "make_drn_train_step",
    "make_raft_train_step",
    "make_train_step",
    "normal_loss_fn",
    "raft_loss_fn",
    "raft_optimizer",
    "replicate",
    "shard",
    "unreplicate",
    "variables_of",
]
