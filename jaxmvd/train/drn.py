"""DRN training state and jitted train step (REFERENCE §5.2: Adam 1e-4, no decay, no clipping)."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from jaxmvd.losses import refinement_loss
from jaxmvd.models.drn import DRN


@flax.struct.dataclass
class DRNTrainState:
    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any


def drn_optimizer(learning_rate: float = 1e-4) -> optax.GradientTransformation:
    """The reference's DRN optimiser: plain Adam, default betas and eps."""
    return optax.adam(learning_rate)


def init_drn_state(variables, optimizer: optax.GradientTransformation) -> DRNTrainState:
    params = variables["params"]
    return DRNTrainState(jnp.zeros((), jnp.int32), params, variables["batch_stats"], optimizer.init(params))


def drn_loss_and_updates(model: DRN, params, batch_stats, batch, kind: str = "laplace"):
    """(loss, (new batch_stats, per-iteration losses)) of one batch in training mode.

    batch: image [B,H,W,3] in [0,1], normals [B,H,W,3], depth [B,H,W,1] (triangulated),
    confidence [B,H,W,2], gt [B,H,W] (0 where unknown)."""
    out, updates = model.apply({"params": params, "batch_stats": batch_stats}, batch["image"],
                               batch["normals"], batch["depth"], batch["confidence"], train=True,
                               mutable=["batch_stats"])
    loss, per_iter = refinement_loss(out["depth"], out["log_scale"], batch["gt"], kind=kind)
    return loss, (updates["batch_stats"], per_iter)


def make_drn_train_step(model: DRN, optimizer: optax.GradientTransformation, kind: str = "laplace",
                        donate: bool = True):
    """A jitted `(state, batch) -> (state, metrics)` step; the state is donated by default."""

    def step(state: DRNTrainState, batch):
        (loss, (batch_stats, per_iter)), grads = jax.value_and_grad(
            lambda p: drn_loss_and_updates(model, p, state.batch_stats, batch, kind), has_aux=True
        )(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": loss, "loss_per_iteration": per_iter, "grad_norm": optax.tree.norm(grads)}
        return DRNTrainState(state.step + 1, params, batch_stats, opt_state), metrics

    return jax.jit(step, donate_argnums=(0,) if donate else ())
