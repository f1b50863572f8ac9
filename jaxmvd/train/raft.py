"""RAFT training on the shared train core: RAFT's sequence loss on GT flow, or the paper's l_o.

Batches (dicts of arrays): loss="sequence": image1, image2 [B, H, W, 3] in [0, 255], flow
[B, H, W, 2], valid [B, H, W]. loss="triangulation": images [B, V+1, H, W, 3] (keyframe first),
gt_depth [B, H, W], K [B, 3, 3], rel_poses [B, V, 4, 4], as `build_sample` gives them stacked;
the V pairs run through RAFT as one batch.
"""

from __future__ import annotations

import jax.numpy as jnp
import optax

from jaxmvd.losses import sequence_loss, triangulation_loss
from jaxmvd.models.raft import RAFT
from jaxmvd.train.core import make_train_step

RAFT_LOSSES = ("sequence", "triangulation")


def raft_optimizer(learning_rate: float = 1e-4, total_steps: int = 100_100, weight_decay: float = 1e-4,
                   clip: float = 1.0) -> optax.GradientTransformation:
    """The reference's RAFT fine-tuning optimiser (REFERENCE §5.1): AdamW (eps 1e-8) under a
    one-cycle schedule (5% linear warm-up, linear annealing), gradient-norm clipping 1.0."""
    schedule = optax.linear_onecycle_schedule(total_steps, learning_rate, pct_start=0.05,
                                              pct_final=1.0, div_factor=25.0,
                                              final_div_factor=1e4)
    return optax.chain(optax.clip_by_global_norm(clip),
                       optax.adamw(schedule, eps=1e-8, weight_decay=weight_decay))


def apply_raft(model: RAFT, iters: int):
    """RAFT in training mode: (params, batch_stats, image1, image2) -> (flows of every iteration
    [M, B, H, W, 2], new batch_stats); batch_stats is {} for the variants without BatchNorm."""

    def run(params, batch_stats, image1, image2):
        variables = {"params": params}
        if batch_stats:
            variables["batch_stats"] = batch_stats
            flows, updates = model.apply(variables, image1, image2, iters=iters, train=True,
                                         mutable=["batch_stats"])
            return flows, updates["batch_stats"]
        return model.apply(variables, image1, image2, iters=iters, train=True), batch_stats

    return run


def keyframe_flows(model: RAFT, iters: int):
    """(params, batch_stats, images [B, V+1, H, W, 3], keyframe first) -> (flows [M, B, V, H, W, 2]
    keyframe -> each view at every iteration, new batch_stats): the B V pairs as one RAFT batch."""
    run = apply_raft(model, iters)

    def flows_of(params, batch_stats, images):
        b, n = images.shape[:2]
        ref = jnp.broadcast_to(images[:, :1], (b, n - 1) + images.shape[2:])
        flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
        flows, new_stats = run(params, batch_stats, flat(ref), flat(images[:, 1:]))
        return flows.reshape((flows.shape[0], b, n - 1) + flows.shape[2:]), new_stats

    return flows_of


def raft_loss_fn(model: RAFT, loss: str = "sequence", iters: int = 12, gamma: float = 0.8):
    """RAFT's `loss_fn(params, batch_stats, batch)` for the train core (all iterations' flows)."""
    if loss not in RAFT_LOSSES:
        raise ValueError(f"loss must be one of {RAFT_LOSSES}, got {loss!r}")
    run, flows_of = apply_raft(model, iters), keyframe_flows(model, iters)

    def loss_fn(params, batch_stats, batch):
        if loss == "sequence":
            flows, new_stats = run(params, batch_stats, batch["image1"], batch["image2"])
            return sequence_loss(flows, batch["flow"], batch["valid"], gamma), (new_stats, {})
        flows, new_stats = flows_of(params, batch_stats, batch["images"])
        value = triangulation_loss(flows, batch["gt_depth"], batch["K"], batch["rel_poses"], gamma)
        return value, (new_stats, {})

    return loss_fn


def make_raft_train_step(model: RAFT, optimizer: optax.GradientTransformation, loss: str = "sequence",
                         iters: int = 12, gamma: float = 0.8, **kwargs):
    """`make_train_step` for RAFT. The sequence loss is a mean over the batch, l_o a sum over it
    (normalised by H W only), so device shares are averaged or summed accordingly."""
    reduction = "mean" if loss == "sequence" else "sum"
    return make_train_step(raft_loss_fn(model, loss, iters, gamma), optimizer, loss_reduction=reduction,
                           **kwargs)
