"""Depth-refinement losses (REFERENCE §5.2), pure and jit-able."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def iteration_weights(num_outputs: int, gamma: float = 1.2):
    """1.2^-(K-k) for k = 0..K (K + 1 = num_outputs): the last output weighs 1."""
    k = jnp.arange(num_outputs, dtype=jnp.float32)
    return gamma ** -(num_outputs - 1 - k)


ERRORS = ("absolute", "relative")
KINDS = ("laplace", "l1", "laplace_decoupled")


def refinement_loss(depths, log_scales, gt, kind: str = "laplace", gamma: float = 1.2,
                    error: str = "absolute"):
    """The DRN loss sum_k 1.2^-(K-k) L_k over the K + 1 outputs, as the reference.

    depths, log_scales: [K+1, B, H, W, 1]; gt: [B, H, W] or [B, H, W, 1], 0 where unknown.
    kind="laplace": L_k = (1 / (H W)) sum_{p, gt > 0} |d_k - gt| e^(-u_k) + u_k, the Laplace negative
    log-likelihood with u the log scale; kind="l1": the same without u. The sum runs over the
    whole batch and is normalised by H*W only (not by B, not by the valid count), as the reference.
    error="relative" replaces |d_k - gt| by |d_k - gt| / gt (u is then the log of a relative
    scale: sigma in metres is e^u d); not the reference's, offered because the absolute error
    lets far pixels dominate and pulls depths towards the middle of the range.
    kind="laplace_decoupled": |d_k - gt| + |sg(d_k) - gt| e^(-u_k) + u_k, with sg = stop_gradient:
    the depth is trained by the plain error (not down-weighted where the net is unsure, which
    lets it give up on hard pixels) and u by the Laplace likelihood of the depth's error, so
    that the uncertainty only ranks errors and never changes the depth. Not the reference's.
    Returns (total, per-iteration L_k [K+1]).
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if error not in ERRORS:
        raise ValueError(f"error must be one of {ERRORS}, got {error!r}")
    if gt.ndim == depths.ndim - 2:
        gt = gt[..., None]
    if gt.shape != depths.shape[1:]:
        raise ValueError(f"GT depth {gt.shape} does not match predictions {depths.shape[1:]}")
    height, width = gt.shape[1:3]
    mask = (gt > 0)[None]
    err = jnp.abs(depths - gt[None])
    if error == "relative":
        # Guard: gt is 0 off the mask; divide by 1 there (those pixels are masked out below).
        err = err / jnp.where(mask, gt[None], 1.0)
    if kind in ("laplace", "laplace_decoupled"):
        # Guard: u of pixels without GT is replaced before exp, so that an extreme u there can
        # not turn into inf * 0 in the gradient.
        u = jnp.where(mask, log_scales, 0.0)
        if kind == "laplace":
            per_pixel = err * jnp.exp(-u) + u
        else:
            per_pixel = err + jax.lax.stop_gradient(err) * jnp.exp(-u) + u
    else:
        per_pixel = err
    per_iter = jnp.sum(jnp.where(mask, per_pixel, 0.0), axis=(1, 2, 3, 4)) / (height * width)
    return jnp.sum(iteration_weights(depths.shape[0], gamma) * per_iter), per_iter


def keyframe_scale_loss(log_keyframe_scale, tri_depth, gt):
    """sum_b |log S_b - log median(gt_b)|: supervision of a per-keyframe scale S [B] (as log S).

    For `DRN(depth_scale="median_global")` S = s e^c (median triangulated depth s, learned
    correction c): the head that predicts c gets its own target, the keyframe's scale error,
    instead of only what the per-pixel loss leaves it, so the per-pixel path is not the one that
    learns whole-frame scale. The median runs over pixels with GT and a triangulated depth
    (tri_depth [B, H, W, 1] or [B, H, W], gt [B, H, W], 0 = none). Summed over the batch, as
    `refinement_loss`. Not the reference's.
    """
    gt = gt.reshape(gt.shape[0], -1)
    valid = (gt > 0) & (tri_depth.reshape(gt.shape) > 0)
    median = jnp.nanmedian(jnp.where(valid, gt, jnp.nan), axis=1)
    # Guard: a keyframe with no scored pixel has a NaN median; it contributes 0 (and log(1)).
    has = jnp.any(valid, axis=1)
    target = jnp.log(jnp.where(has, median, 1.0))
    return jnp.sum(jnp.where(has, jnp.abs(log_keyframe_scale - jax.lax.stop_gradient(target)), 0.0))
