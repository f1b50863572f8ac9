"""Surface normals of a depth map (camera frame, unit, facing the camera)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxmvd.geometry.camera import backproject


def normals_from_depth(
    depth: Float[Array, "... h w"], intrinsics: Float[Array, "... 3 3"]
) -> Float[Array, "... h w 3"]:
    """Unit normals n = unit(dX/du x dX/dv) from central differences of the back-projected points.

    Normals point towards the camera (n . X < 0, OpenCV axes). A pixel gets the zero vector
    where it or one of its four neighbours has invalid depth (0), and on the one-pixel border.
    """
    points = backproject(depth, intrinsics)
    valid = depth > 0
    du = points[..., 1:-1, 2:, :] - points[..., 1:-1, :-2, :]
    dv = points[..., 2:, 1:-1, :] - points[..., :-2, 1:-1, :]
    normal = jnp.cross(du, dv)
    ok = (
        valid[..., 1:-1, 1:-1] & valid[..., 1:-1, 2:] & valid[..., 1:-1, :-2]
        & valid[..., 2:, 1:-1] & valid[..., :-2, 1:-1]
    )
    norm = jnp.linalg.norm(normal, axis=-1, keepdims=True)
    ok = ok & (norm[..., 0] > 1e-12)
    # Guard: a zero cross product (flat-lined depth or invalid pixels) has no direction.
    normal = normal / jnp.where(ok[..., None], norm, 1.0)
    facing = jnp.sum(normal * points[..., 1:-1, 1:-1, :], axis=-1, keepdims=True) > 0
    normal = jnp.where(facing, -normal, normal)
    normal = jnp.where(ok[..., None], normal, 0.0)
    pad = [(0, 0)] * (normal.ndim - 3) + [(1, 1), (1, 1), (0, 0)]
    return jnp.pad(normal, pad)
