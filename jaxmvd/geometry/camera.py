"""Pinhole cameras, rigid poses, projection and the flow a depth map induces.

Conventions (DESIGN "Conventions"): poses are 4x4 camera-to-world matrices in metres with
OpenCV axes (x right, y down, z forward); pixel (u, v) = (column, row) has its centre at
integer coordinates; depth is z-depth in metres, 0 = invalid. Everything here is pure jnp,
jit-able and broadcasts over leading batch axes.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

# Points closer than this to the camera plane (metres) cannot be projected: the guard keeps
# 1/z finite for points at or behind the camera.
MIN_PROJECTION_DEPTH = 1e-6


def rigid_inverse(pose: Float[Array, "... 4 4"]) -> Float[Array, "... 4 4"]:
    """Inverse of a rigid transform [R t; 0 1] as [R^T, -R^T t; 0 1] (exact, no LU)."""
    rot = pose[..., :3, :3]
    trans = pose[..., :3, 3:]
    rot_t = jnp.swapaxes(rot, -1, -2)
    top = jnp.concatenate([rot_t, -rot_t @ trans], axis=-1)
    bottom = jnp.broadcast_to(
        jnp.asarray([0.0, 0.0, 0.0, 1.0], pose.dtype), top.shape[:-2] + (1, 4)
    )
    return jnp.concatenate([top, bottom], axis=-2)


def relative_pose(
    cam_to_world_ref: Float[Array, "... 4 4"], cam_to_world_view: Float[Array, "... 4 4"]
) -> Float[Array, "... 4 4"]:
    """T_{view<-ref} = inv(T_view) @ T_ref: maps reference-camera points into the view's camera."""
    return rigid_inverse(cam_to_world_view) @ cam_to_world_ref


def pixel_grid(height: int, width: int, dtype=jnp.float32) -> Float[Array, "h w 2"]:
    """(u, v) pixel coordinates, u = column, v = row, centres at integers (no +0.5)."""
    v, u = jnp.meshgrid(
        jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype), indexing="ij"
    )
    return jnp.stack([u, v], axis=-1)


def pixel_to_ray(
    uv: Float[Array, "... 2"], intrinsics: Float[Array, "... 3 3"]
) -> Float[Array, "... 3"]:
    """Homogeneous ray K^-1 [u, v, 1] (z component 1, not unit), skew included.

    `intrinsics` broadcasts against the leading axes of `uv` after the spatial axes have been
    accounted for by the caller (pass K[..., None, None, :, :] for [..., H, W, 2] grids).
    """
    fx, fy = intrinsics[..., 0, 0], intrinsics[..., 1, 1]
    skew, cx, cy = intrinsics[..., 0, 1], intrinsics[..., 0, 2], intrinsics[..., 1, 2]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - skew * y) / fx
    return jnp.stack([x, y, jnp.ones_like(x)], axis=-1)


def project(
    points: Float[Array, "... 3"], intrinsics: Float[Array, "... 3 3"]
) -> tuple[Float[Array, "... 2"], Float[Array, ...]]:
    """Project camera-frame points to pixels. Returns (uv, in_front); uv is 0 where not in front."""
    z = points[..., 2]
    in_front = z > MIN_PROJECTION_DEPTH
    # Guard: a point at or behind the camera has no image; divide by 1 there so that neither the
    # value nor its gradient becomes inf/NaN, and report it through `in_front`.
    safe_z = jnp.where(in_front, z, 1.0)
    x, y = points[..., 0] / safe_z, points[..., 1] / safe_z
    fx, fy = intrinsics[..., 0, 0], intrinsics[..., 1, 1]
    skew, cx, cy = intrinsics[..., 0, 1], intrinsics[..., 0, 2], intrinsics[..., 1, 2]
    uv = jnp.stack([fx * x + skew * y + cx, fy * y + cy], axis=-1)
    return jnp.where(in_front[..., None], uv, 0.0), in_front


def backproject(
    depth: Float[Array, "... h w"], intrinsics: Float[Array, "... 3 3"]
) -> Float[Array, "... h w 3"]:
    """Camera-frame 3-D points z * K^-1 [u, v, 1] of every pixel of a z-depth map."""
    height, width = depth.shape[-2:]
    grid = jnp.broadcast_to(pixel_grid(height, width, depth.dtype), depth.shape + (2,))
    rays = pixel_to_ray(grid, intrinsics[..., None, None, :, :])
    return depth[..., None] * rays


def transform_points(
    pose: Float[Array, "... 4 4"], points: Float[Array, "... 3"]
) -> Float[Array, "... 3"]:
    """Apply a rigid 4x4 transform to points; `pose` broadcasts over the points' leading axes."""
    rot, trans = pose[..., :3, :3], pose[..., :3, 3]
    return jnp.einsum("...ij,...j->...i", rot, points) + trans


def flow_from_depth(
    depth: Float[Array, "... h w"],
    intrinsics: Float[Array, "... 3 3"],
    rel_pose: Float[Array, "... 4 4"],
    return_valid: bool = False,
):
    """Optical flow from the reference to a view induced by the reference depth and pose.

    depth: z-depth of the reference in metres (0 = invalid); intrinsics: K of both images (same
    camera); rel_pose: T_{view<-ref}. Returns flow [..., H, W, 2] = (dx, dy) in pixels; where the
    depth is invalid or the point lands behind the view camera the flow is 0. With
    `return_valid=True` also returns the boolean validity map [..., H, W].
    """
    height, width = depth.shape[-2:]
    points_ref = backproject(depth, intrinsics)
    points_view = transform_points(rel_pose[..., None, None, :, :], points_ref)
    uv_view, in_front = project(points_view, intrinsics[..., None, None, :, :])
    valid = in_front & (depth > 0)
    grid = jnp.broadcast_to(pixel_grid(height, width, depth.dtype), uv_view.shape)
    flow = jnp.where(valid[..., None], uv_view - grid, 0.0)
    return (flow, valid) if return_valid else flow


def scale_intrinsics(intrinsics: np.ndarray, scale_x: float, scale_y: float) -> np.ndarray:
    """K (NumPy, 3x3) for an image resized by (scale_x, scale_y), pixel centres at integers.

    A resize maps u -> (u + 0.5) * s - 0.5 (the convention of OpenCV and PIL area/bilinear
    resizing), so fx and the skew scale by s_x, fy by s_y, and the principal point also takes
    the half-pixel shift.
    """
    k = np.asarray(intrinsics, dtype=np.float64)
    out = np.array(k)
    out[0, 0], out[0, 1], out[1, 1] = k[0, 0] * scale_x, k[0, 1] * scale_x, k[1, 1] * scale_y
    out[0, 2] = (k[0, 2] + 0.5) * scale_x - 0.5
    out[1, 2] = (k[1, 2] + 0.5) * scale_y - 0.5
    return out


def rotation_angle(rotation: Float[Array, "... 3 3"]) -> Float[Array, ...]:
    """Angle (radians) of a rotation matrix, from its trace, clipped for round-off."""
    trace = rotation[..., 0, 0] + rotation[..., 1, 1] + rotation[..., 2, 2]
    return jnp.arccos(jnp.clip((trace - 1.0) / 2.0, -1.0, 1.0))
