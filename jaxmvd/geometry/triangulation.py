"""Closed-form multi-view triangulation of dense flow with two confidence scores.

Exactly the reference's formulas (REFERENCE §2.3): for reference pixel (u, v) with
homogeneous ray beta = K^-1 [u, v, 1] (not unit) and view k with T_{k<-ref} = [R_k | t_k],

    a_k = R_k beta,  b_k = unit(K^-1 [u + du, v + dv, 1]),
    s_k = b_k x a_k,  r_k = b_k x t_k,          (collinearity b_k x (z a_k + t_k) = z s_k + r_k)
    H_k = s_k . s_k,  z_k = -(s_k . r_k) / H_k,   valid iff lo < z_k < hi,
    H = sum_k H_k,    z* = sum_k H_k z_k / (H + 1e-12),
    residual = sqrt(sum_valid ||z* s_k + r_k||^2),   sqrt_hessian = sqrt(H).

Invalid views contribute nothing; a pixel with no valid view gets depth 0.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxmvd.geometry.camera import pixel_grid, pixel_to_ray

# A view whose Hessian s.s is below this carries no depth information (|s| < 1e-10: zero
# parallax or a ray through the view's centre). It is treated as invalid, and the division by
# H_k is done against 1 there, so that neither z_k nor its gradient becomes inf/NaN. (The
# reference adds 1e-30, whose square underflows float32 in the backward pass.)
MIN_VIEW_HESSIAN = 1e-20
# Fused denominator guard, as the reference (+1e-12).
FUSED_HESSIAN_EPS = 1e-12
# sqrt has an infinite derivative at 0; below this the square root is taken as 0 with a zero
# gradient.
SQRT_FLOOR = 1e-30


class Triangulation(NamedTuple):
    """Fused depth (m, 0 = invalid), residual norm rho (m) and sqrt of the Hessian, [..., H, W]."""

    depth: Array
    residual: Array
    sqrt_hessian: Array


def _safe_sqrt(x):
    positive = x > SQRT_FLOOR
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def _unit(x):
    # The bearing has z = 1, so its norm is >= 1: no guard is needed.
    return x / jnp.linalg.norm(x, axis=-1, keepdims=True)


def collinearity_terms(
    flows: Float[Array, "... v h w 2"],
    intrinsics: Float[Array, "... 3 3"],
    rel_poses: Float[Array, "... v 4 4"],
) -> tuple[Float[Array, "... v h w 3"], Float[Array, "... v h w 3"]]:
    """(s_k, r_k) per view and pixel: the residual of depth z in view k is z * s_k + r_k."""
    height, width = flows.shape[-3:-1]
    grid = pixel_grid(height, width, flows.dtype)
    k = intrinsics[..., None, None, None, :, :]  # over (v, h, w)
    beta = pixel_to_ray(grid, intrinsics[..., None, None, :, :])  # [..., H, W, 3]
    bearing = _unit(pixel_to_ray(grid + flows, k))  # [..., V, H, W, 3]
    rot = rel_poses[..., :3, :3][..., None, None, :, :]
    trans = rel_poses[..., :3, 3][..., None, None, :]
    a = jnp.einsum("...ij,...j->...i", rot, beta[..., None, :, :, :])
    s = jnp.cross(bearing, a)
    r = jnp.cross(bearing, jnp.broadcast_to(trans, bearing.shape))
    return s, r


def triangulate(
    flows: Float[Array, "... v h w 2"],
    intrinsics: Float[Array, "... 3 3"],
    rel_poses: Float[Array, "... v 4 4"],
    depth_range: tuple[float, float] = (0.1, 10.0),
) -> Triangulation:
    """Triangulate every reference pixel from its flow to V views (REFERENCE §2.3).

    flows: keyframe -> view k, pixels (dx, dy); intrinsics: K shared by all views, at the flow
    resolution; rel_poses: T_{k<-ref}. Per view the closed-form least-squares depth z_k is kept
    only inside `depth_range` (open interval, metres); views are fused weighted by their
    Hessians. Finite values and gradients everywhere, including zero parallax and pixels whose
    every view is invalid.
    """
    lo, hi = depth_range
    s, r = collinearity_terms(flows, intrinsics, rel_poses)
    hess_k = jnp.sum(s * s, axis=-1)
    informative = hess_k > MIN_VIEW_HESSIAN
    z_k = -jnp.sum(s * r, axis=-1) / jnp.where(informative, hess_k, 1.0)
    valid = informative & (z_k > lo) & (z_k < hi)
    hess_k = jnp.where(valid, hess_k, 0.0)
    z_k = jnp.where(valid, z_k, 0.0)

    hess = jnp.sum(hess_k, axis=-3)
    depth = jnp.sum(hess_k * z_k, axis=-3) / (hess + FUSED_HESSIAN_EPS)
    depth = jnp.where(jnp.any(valid, axis=-3), depth, 0.0)
    # sum_valid ||z* s_k + r_k||^2 equals the reference's sum_k H_k (z* - z_k)^2 + e_k, but is
    # evaluated directly: r.r - H z^2 cancels catastrophically in float32.
    res_k = jnp.sum(jnp.square(depth[..., None, :, :, None] * s + r), axis=-1)
    residual = _safe_sqrt(jnp.sum(jnp.where(valid, res_k, 0.0), axis=-3))
    return Triangulation(depth, residual, _safe_sqrt(hess))


def residual_at_depth(
    depth: Float[Array, "... h w"],
    flows: Float[Array, "... v h w 2"],
    intrinsics: Float[Array, "... 3 3"],
    rel_poses: Float[Array, "... v 4 4"],
) -> Float[Array, "... h w"]:
    """sum_k ||d s_k + r_k||^2 at a given depth (no validity gate): the flow loss's residual."""
    s, r = collinearity_terms(flows, intrinsics, rel_poses)
    per_view = jnp.sum(jnp.square(depth[..., None, :, :, None] * s + r), axis=-1)
    return jnp.sum(per_view, axis=-3)
