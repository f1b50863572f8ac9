"""Flow losses: RAFT's sequence loss and the paper's triangulation loss l_o (Eq. 2)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxmvd.geometry.triangulation import residual_at_depth


def sequence_loss(
    flows: Float[Array, "m b h w 2"],
    flow_gt: Float[Array, "b h w 2"],
    valid: Float[Array, "b h w"],
    gamma: float = 0.8,
    max_flow: float = 400.0,
) -> Array:
    """RAFT's loss: sum_i gamma^(M-1-i) mean(valid * |flow_i - gt|), as the original.

    Pixels count when valid >= 0.5 and |gt| < max_flow; the mean runs over all B*H*W*2 entries
    (invalid ones contribute 0), exactly as princeton-vl/RAFT's train.py.
    """
    num = flows.shape[0]
    mag = jnp.sqrt(jnp.sum(jnp.square(flow_gt), axis=-1))
    mask = ((valid >= 0.5) & (mag < max_flow)).astype(flows.dtype)[..., None]
    weights = gamma ** jnp.arange(num - 1, -1, -1, dtype=flows.dtype)
    per_iter = jnp.mean(mask[None] * jnp.abs(flows - flow_gt[None]), axis=(1, 2, 3, 4))
    return jnp.sum(weights * per_iter)


def triangulation_loss(
    flows: Float[Array, "m b v h w 2"],
    depth_gt: Float[Array, "b h w"],
    intrinsics: Float[Array, "b 3 3"],
    rel_poses: Float[Array, "b v 4 4"],
    gamma: float = 0.8,
) -> Array:
    """The paper's flow loss l_o (REFERENCE §2.2): the triangulation residual at GT depth.

    Per RAFT iteration j: L_j = (1 / (H W)) sum over batch pixels with d* > 0 of
    sum_k ||d* s_k + r_k||^2 (no validity gate); l_o = sum_j 0.8^(M-j) L_j / sum_j 0.8^(M-j).
    Zero exactly when every view's flow is the one GT depth induces.
    """
    num = flows.shape[0]
    height, width = depth_gt.shape[-2:]
    valid = depth_gt > 0
    # Residual per iteration: broadcast GT depth, K and poses over the iteration axis.
    res = residual_at_depth(depth_gt[None], flows, intrinsics[None], rel_poses[None])
    per_iter = jnp.sum(jnp.where(valid[None], res, 0.0), axis=(1, 2, 3)) / (height * width)
    weights = gamma ** jnp.arange(num - 1, -1, -1, dtype=flows.dtype)
    return jnp.sum(weights * per_iter) / jnp.sum(weights)
