"""RAFT training state and jitted train steps for the sequence loss and the paper's l_o."""

from __future__ import annotations

import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from jaxmvd.losses import sequence_loss, triangulation_loss
from jaxmvd.models.raft import RAFT


@flax.struct.dataclass
class RAFTTrainState:
    """The whole training state as one pytree."""

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any


def raft_optimizer(learning_rate: float = 1e-4, total_steps: int = 100_100, weight_decay: float = 1e-4,
                   clip: float = 1.0) -> optax.GradientTransformation:
    """The reference's RAFT fine-tuning optimiser (REFERENCE §5.1): AdamW (eps 1e-8) under a
    one-cycle schedule (5% linear warm-up, linear annealing), gradient-norm clipping 1.0."""
    schedule = optax.linear_onecycle_schedule(total_steps, learning_rate, pct_start=0.05,
                                              pct_final=1.0, div_factor=25.0,
                                              final_div_factor=1e4)
    return optax.chain(optax.clip_by_global_norm(clip),
                       optax.adamw(schedule, eps=1e-8, weight_decay=weight_decay))


def init_raft_state(variables, optimizer: optax.GradientTransformation) -> RAFTTrainState:
    params = variables["params"]
    return RAFTTrainState(jnp.zeros((), jnp.int32), params, variables.get("batch_stats", {}),
                          optimizer.init(params))


def make_raft_train_step(model: RAFT, optimizer: optax.GradientTransformation, loss: str = "sequence",
                         iters: int = 12, gamma: float = 0.8):
    """A jitted `(state, batch) -> (state, metrics)` step, state donated.

    loss="sequence": batch has image1, image2 [B, H, W, 3] in [0, 255], flow [B, H, W, 2],
    valid [B, H, W]. loss="triangulation": batch has images [B, V+1, H, W, 3] (keyframe first),
    depth [B, H, W] (GT), K [B, 3, 3], rel_poses [B, V, 4, 4], as `build_sample` gives them
    stacked; the V pairs run through RAFT as one batch.
    """
    if loss not in ("sequence", "triangulation"):
        raise ValueError(f"loss must be 'sequence' or 'triangulation', got {loss!r}")

    def run(params, batch_stats, image1, image2):
        variables = {"params": params}
        if batch_stats:
            variables["batch_stats"] = batch_stats
            flows, updates = model.apply(variables, image1, image2, iters=iters, train=True,
                                         mutable=["batch_stats"])
            return flows, updates["batch_stats"]
        return model.apply(variables, image1, image2, iters=iters, train=True), batch_stats

    def loss_fn(params, batch_stats, batch):
        if loss == "sequence":
            flows, new_stats = run(params, batch_stats, batch["image1"], batch["image2"])
            value = sequence_loss(flows, batch["flow"], batch["valid"], gamma)
        else:
            images = batch["images"]
            b, n = images.shape[:2]
            ref = jnp.broadcast_to(images[:, :1], (b, n - 1) + images.shape[2:])
            flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
            flows, new_stats = run(params, batch_stats, flat(ref), flat(images[:, 1:]))
            flows = flows.reshape((flows.shape[0], b, n - 1) + flows.shape[2:])
            value = triangulation_loss(flows, batch["depth"], batch["K"], batch["rel_poses"], gamma)
        return value, new_stats

    @functools.partial(jax.jit, donate_argnums=0)
    def step(state: RAFTTrainState, batch):
        (value, new_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, state.batch_stats, batch)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": value, "grad_norm": optax.tree.norm(grads)}
        return RAFTTrainState(state.step + 1, params, new_stats, opt_state), metrics

    return step
