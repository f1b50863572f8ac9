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

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

# A view whose Hessian s.s is below this carries no depth information (|s| < 1e-6 rad of
# parallax, ~1/2000 pixel at f = 500: float32 round-off of the bearings alone makes H ~ 1e-14
# under pure rotation). It is treated as invalid, and the division by H_k is done against 1
# there. The floor must also keep the backward pass finite: z_k's derivative has 1/H_k^2, which
# overflows float32 for H_k below ~1e-19 (an earlier floor of 1e-20 gave NaN gradients at
# H_k = 5.4e-20 under pure rotation). The reference adds 1e-30, whose square underflows.
MIN_VIEW_HESSIAN = 1e-12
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


def _cross(a, b):
    ax, ay, az = a
    bx, by, bz = b
    return (ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx)


def _sum_views(x):
    """Sum over the view axis (-3) as an unrolled chain of adds: XLA:CPU's reduction over a
    short major axis is ~10x slower than the elementwise adds it fuses into."""
    out = x[..., 0, :, :]
    for k in range(1, x.shape[-3]):
        out = out + x[..., k, :, :]
    return out


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _terms(flows, intrinsics, rel_poses):
    """(s_k, r_k) as component tuples of [..., V, H, W] arrays.

    Component-wise ("structure of arrays") rather than [..., 3] vectors: a trailing axis of 3
    vectorises badly on CPU and this function is the triangulation's whole cost.
    """
    height, width = flows.shape[-3:-1]
    v, u = jnp.meshgrid(jnp.arange(height, dtype=flows.dtype), jnp.arange(width, dtype=flows.dtype),
                        indexing="ij")
    u, v = jnp.broadcast_to(u, flows.shape[:-1]), jnp.broadcast_to(v, flows.shape[:-1])
    k = intrinsics[..., None, None, None, :, :]  # broadcast over (v, h, w)
    fx, fy, skew, cx, cy = k[..., 0, 0], k[..., 1, 1], k[..., 0, 1], k[..., 0, 2], k[..., 1, 2]
    # Reference ray beta = K^-1 [u, v, 1] (not unit), then a_k = R_k beta.
    beta_y = (v - cy) / fy
    beta_x = (u - cx - skew * beta_y) / fx
    rot = rel_poses[..., None, None, :3, :3]
    a = tuple(rot[..., i, 0] * beta_x + rot[..., i, 1] * beta_y + rot[..., i, 2] for i in range(3))
    # Unit bearing of the matched pixel in view k; its z is 1 before normalising, so the norm
    # is >= 1 and needs no guard.
    b_y = (v + flows[..., 1] - cy) / fy
    b_x = (u + flows[..., 0] - cx - skew * b_y) / fx
    inv_norm = jax.lax.rsqrt(b_x * b_x + b_y * b_y + 1.0)
    b = (b_x * inv_norm, b_y * inv_norm, inv_norm)
    trans = rel_poses[..., None, None, :3, 3]
    t = (trans[..., 0], trans[..., 1], trans[..., 2])
    return _cross(b, a), _cross(b, t)


def collinearity_terms(
    flows: Float[Array, "... v h w 2"],
    intrinsics: Float[Array, "... 3 3"],
    rel_poses: Float[Array, "... v 4 4"],
) -> tuple[Float[Array, "... v h w 3"], Float[Array, "... v h w 3"]]:
    """(s_k, r_k) per view and pixel: the residual of depth z in view k is z * s_k + r_k."""
    s, r = _terms(flows, intrinsics, rel_poses)
    return jnp.stack(s, axis=-1), jnp.stack(r, axis=-1)


def _view_depths(s, r):
    """(H_k, z_k, informative) per view: the Hessian, the single-view least-squares depth and
    whether the view has parallax enough to carry one (H_k > MIN_VIEW_HESSIAN)."""
    hess_k = _dot(s, s)
    informative = hess_k > MIN_VIEW_HESSIAN
    return hess_k, -_dot(s, r) / jnp.where(informative, hess_k, 1.0), informative


def _scale_of(s, r, flow_valid):
    """`keyframe_scale` from the collinearity terms."""
    _, z_k, informative = _view_depths(s, r)
    usable = informative & (z_k > 0)
    if flow_valid is not None:
        usable = usable & flow_valid
    flat = lambda x: x.reshape(x.shape[:-3] + (-1,))  # noqa: E731  [..., V, H, W] -> [..., V H W]
    median = jnp.nanmedian(jnp.where(flat(usable), flat(z_k), jnp.nan), axis=-1)
    # Guard: no usable view (zero parallax everywhere) leaves nanmedian NaN; keep metric units.
    return jnp.where(jnp.any(flat(usable), axis=-1), median, 1.0)


def keyframe_scale(
    flows: Float[Array, "... v h w 2"],
    intrinsics: Float[Array, "... 3 3"],
    rel_poses: Float[Array, "... v 4 4"],
    flow_valid: Bool[Array, "... v h w"] | None = None,
) -> Float[Array, ...]:
    """The keyframe's scene scale: the median of its views' single-view depths z_k in front of
    the camera (z_k > 0, views with parallax, valid flow), [...]. Scaling the world by s scales
    it by s exactly, so a depth gate in its units is scale-free. 1 where no view has a depth."""
    return _scale_of(*_terms(flows, intrinsics, rel_poses), flow_valid)


def triangulate_relative(
    flows: Float[Array, "... v h w 2"],
    intrinsics: Float[Array, "... 3 3"],
    rel_poses: Float[Array, "... v 4 4"],
    relative_range: tuple[float, float],
    flow_valid: Bool[Array, "... v h w"] | None = None,
) -> tuple[Triangulation, Float[Array, ...]]:
    """(`triangulate` with the depth gate `relative_range` in units of the keyframe's own scale
    (`keyframe_scale`), that scale [...]): the scale-free triangulation. The world scaled by s
    gives s times the depth and residual, the same sqrt Hessian and the same valid pixels."""
    s, r = _terms(flows, intrinsics, rel_poses)  # once, for the scale and the fusion
    scale = jax.lax.stop_gradient(_scale_of(s, r, flow_valid))
    lo, hi = relative_range
    bound = scale[..., None, None, None]  # broadcast over (view, row, column)
    return _fuse(s, r, (lo * bound, hi * bound), flow_valid), scale


def triangulate(
    flows: Float[Array, "... v h w 2"],
    intrinsics: Float[Array, "... 3 3"],
    rel_poses: Float[Array, "... v 4 4"],
    depth_range: tuple = (0.1, 10.0),
    flow_valid: Bool[Array, "... v h w"] | None = None,
) -> Triangulation:
    """Triangulate every reference pixel from its flow to V views (REFERENCE §2.3).

    flows: keyframe -> view k, pixels (dx, dy); intrinsics: K shared by all views, at the flow
    resolution; rel_poses: T_{k<-ref}. Per view the closed-form least-squares depth z_k is kept
    only inside `depth_range` (open interval, metres; arrays that broadcast against
    [..., V, H, W] for a per-keyframe gate, as `triangulate_relative`); views are fused weighted by their
    Hessians. `flow_valid` (optional) marks the flows that are matches at all (e.g. GT-induced
    flow is undefined where the point lies behind a view camera): other views of that pixel are
    left out, as an out-of-range z_k is. Finite values and gradients everywhere, including zero
    parallax and pixels whose every view is invalid.
    """
    return _fuse(*_terms(flows, intrinsics, rel_poses), depth_range, flow_valid)


def _fuse(s, r, depth_range, flow_valid) -> Triangulation:
    """`triangulate` from the collinearity terms (s_k, r_k)."""
    lo, hi = depth_range
    hess_k, z_k, informative = _view_depths(s, r)
    valid = informative & (z_k > lo) & (z_k < hi)
    if flow_valid is not None:
        valid = valid & flow_valid
    hess_k = jnp.where(valid, hess_k, 0.0)
    z_k = jnp.where(valid, z_k, 0.0)

    hess = _sum_views(hess_k)
    depth = _sum_views(hess_k * z_k) / (hess + FUSED_HESSIAN_EPS)
    # Every valid view has H_k > MIN_VIEW_HESSIAN, so H > 0 exactly when some view is valid.
    depth = jnp.where(hess > 0, depth, 0.0)
    # sum_valid ||z* s_k + r_k||^2 equals the reference's sum_k H_k (z* - z_k)^2 + e_k, but is
    # evaluated directly: r.r - H z^2 cancels catastrophically in float32.
    z = depth[..., None, :, :]
    res_k = sum(jnp.square(z * s_i + r_i) for s_i, r_i in zip(s, r))
    residual = _safe_sqrt(_sum_views(jnp.where(valid, res_k, 0.0)))
    return Triangulation(depth, residual, _safe_sqrt(hess))


def residual_at_depth(
    depth: Float[Array, "... h w"],
    flows: Float[Array, "... v h w 2"],
    intrinsics: Float[Array, "... 3 3"],
    rel_poses: Float[Array, "... v 4 4"],
) -> Float[Array, "... h w"]:
    """sum_k ||d s_k + r_k||^2 at a given depth (no validity gate): the flow loss's residual."""
    s, r = _terms(flows, intrinsics, rel_poses)
    z = depth[..., None, :, :]
    return _sum_views(sum(jnp.square(z * s_i + r_i) for s_i, r_i in zip(s, r)))
