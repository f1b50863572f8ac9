"""Surface normals of a depth map (camera frame, unit, facing the camera)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxmvd.geometry.camera import backproject


def normals_from_depth(
    depth: Float[Array, "... h w"], intrinsics: Float[Array, "... 3 3"], step: int = 1
) -> Float[Array, "... h w 3"]:
    """Unit normals n = unit(dX/du x dX/dv) from central differences of the back-projected points.

    `step` is the half-width of the differences in pixels: 1 by default; a few pixels suit
    quantised sensor depth, whose 1-pixel differences are mostly quantisation steps.
    Normals point towards the camera (n . X < 0, OpenCV axes). A pixel gets the zero vector
    where it or one of its four stencil neighbours has invalid depth (0), and on the `step`-wide
    border.
    """
    s = int(step)
    if s < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    points = backproject(depth, intrinsics)
    valid = depth > 0
    inner = (slice(s, -s), slice(s, -s))
    right, left = (slice(s, -s), slice(2 * s, None)), (slice(s, -s), slice(None, -2 * s))
    down, up = (slice(2 * s, None), slice(s, -s)), (slice(None, -2 * s), slice(s, -s))
    du = points[..., right[0], right[1], :] - points[..., left[0], left[1], :]
    dv = points[..., down[0], down[1], :] - points[..., up[0], up[1], :]
    normal = jnp.cross(du, dv)
    ok = valid[..., inner[0], inner[1]]
    for rows, cols in (right, left, down, up):
        ok = ok & valid[..., rows, cols]
    norm = jnp.linalg.norm(normal, axis=-1, keepdims=True)
    ok = ok & (norm[..., 0] > 1e-12)
    # Guard: a zero cross product (flat-lined depth or invalid pixels) has no direction.
    normal = normal / jnp.where(ok[..., None], norm, 1.0)
    facing = jnp.sum(normal * points[..., inner[0], inner[1], :], axis=-1, keepdims=True) > 0
    normal = jnp.where(facing, -normal, normal)
    normal = jnp.where(ok[..., None], normal, 0.0)
    pad = [(0, 0)] * (normal.ndim - 3) + [(s, s), (s, s), (0, 0)]
    return jnp.pad(normal, pad)
