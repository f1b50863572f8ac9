"""DRN training (REFERENCE §5.2: Adam 1e-4, no decay, no clipping) on the shared train core.

A DRN batch is a dict of arrays (keys as `jaxmvd.pipeline.drn_inputs` makes them):
image [B, H, W, 3] in [0, 1], normals [B, H, W, 3], tri_depth [B, H, W, 1] (triangulated, 0 =
none), confidence [B, H, W, 2] (residual, sqrt Hessian), gt_depth [B, H, W] (0 = unknown).
"""

from __future__ import annotations

import jax.numpy as jnp
import optax

from jaxmvd.losses import keyframe_scale_loss, refinement_loss
from jaxmvd.models.drn import DRN, median_depth_scale
from jaxmvd.train.core import make_train_step


def drn_optimizer(learning_rate: float = 1e-4) -> optax.GradientTransformation:
    """The reference's DRN optimiser: plain Adam, default betas and eps."""
    return optax.adam(learning_rate)


def drn_loss_fn(model: DRN, kind: str = "laplace", error: str = "absolute", scale_weight: float = 0.0):
    """The DRN's `loss_fn(params, batch_stats, batch)` for the train core (training mode).

    kind and error as `refinement_loss`. scale_weight > 0 (needs `depth_scale="median_global"`)
    adds scale_weight * `keyframe_scale_loss` of the per-keyframe scale s e^c. Metrics: the
    per-iteration losses L_k [K+1] (and the scale loss when it is on)."""
    if scale_weight > 0 and model.depth_scale != "median_global":
        raise ValueError("scale_weight > 0 needs DRN(depth_scale='median_global')")

    def loss_fn(params, batch_stats, batch):
        out, updates = model.apply({"params": params, "batch_stats": batch_stats}, batch["image"],
                                   batch["normals"], batch["tri_depth"], batch["confidence"], train=True,
                                   mutable=["batch_stats"])
        loss, per_iter = refinement_loss(out["depth"], out["log_scale"], batch["gt_depth"], kind=kind,
                                         error=error)
        metrics = {"loss_per_iteration": per_iter}
        if scale_weight > 0:
            log_scale = jnp.log(median_depth_scale(batch["tri_depth"]).reshape(-1)) + out["log_correction"]
            scale_loss = keyframe_scale_loss(log_scale, batch["tri_depth"], batch["gt_depth"])
            loss = loss + scale_weight * scale_loss
            metrics["scale_loss"] = scale_loss
        return loss, (updates["batch_stats"], metrics)

    return loss_fn


def make_drn_train_step(model: DRN, optimizer: optax.GradientTransformation, kind: str = "laplace",
                        error: str = "absolute", scale_weight: float = 0.0, **kwargs):
    """`make_train_step` for the DRN. The reference's loss is a sum over the batch (normalised by
    H W only), so device shares are summed."""
    return make_train_step(drn_loss_fn(model, kind, error, scale_weight), optimizer, loss_reduction="sum",
                           **kwargs)
