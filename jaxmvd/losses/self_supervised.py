"""Losses that need no ground-truth depth: what a posed image sequence says about its own depth.

- `reprojection_loss`: the views warped into the keyframe by the predicted depth and the known
  poses, compared by SSIM + L1 (Monodepth2, Godard et al. 2019: the per-pixel minimum over the
  views, and auto-masking of pixels that an unwarped view already matches as well);
- `smoothness_loss`: edge-aware smoothness of mean-normalised inverse depth (Monodepth2).

All pure jnp, batched over a leading axis, jit- and grad-able. The keyframe may be a crop of
the full image (training crops): `corners` says where, and the views stay whole.
"""

from __future__ import annotations

import dm_pix
import jax
import jax.numpy as jnp

from jaxmvd.geometry.camera import backproject, project, transform_points

SSIM_WEIGHT = 0.85  # alpha of alpha (1 - SSIM) / 2 + (1 - alpha) L1, as Monodepth2
# Where a pixel of a view falls outside that view: its error is this, above any real one
# (SSIM + L1 of images in [0, 1] is at most 1.15), so the minimum over views takes another.
OUTSIDE = 10.0


def _box3(z):
    """3x3 mean of [..., H, W, C] with reflected borders (the same size out): SSIM's window."""
    pad = [(0, 0)] * (z.ndim - 3) + [(1, 1), (1, 1), (0, 0)]
    zp = jnp.pad(z, pad, mode="reflect")
    window = (1,) * (z.ndim - 3) + (3, 3, 1)
    return jax.lax.reduce_window(zp, 0.0, jax.lax.add, window, (1,) * z.ndim, "VALID") / 9.0


def photometric_error(a, b):
    """Per-pixel alpha (1 - SSIM) / 2 + (1 - alpha) |a - b| of images [..., H, W, 3] in [0, 1],
    averaged over channels: [..., H, W]. SSIM over 3x3 windows (dm-pix, a box filter); a and b
    broadcast."""
    a, b = jnp.broadcast_arrays(a, b)
    ssim = dm_pix.ssim(a, b, max_val=1.0, filter_fn=_box3, return_map=True)
    dssim = jnp.clip((1.0 - ssim) / 2.0, 0.0, 1.0)
    return jnp.mean(SSIM_WEIGHT * dssim + (1.0 - SSIM_WEIGHT) * jnp.abs(a - b), axis=-1)


def sample_bilinear(image, uv):
    """image [H, W, C] at sub-pixel (u, v) [..., 2] (u = column): bilinear, borders clamped.
    Returns (values [..., C], inside [...]: within the image's pixel centres)."""
    height, width = image.shape[:2]
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
    u = jnp.clip(u, 0.0, width - 1.0)
    v = jnp.clip(v, 0.0, height - 1.0)
    u0 = jnp.clip(jnp.floor(u), 0, width - 2).astype(jnp.int32)
    v0 = jnp.clip(jnp.floor(v), 0, height - 2).astype(jnp.int32)
    du, dv = (u - u0)[..., None], (v - v0)[..., None]
    top = image[v0, u0] * (1 - du) + image[v0, u0 + 1] * du
    bottom = image[v0 + 1, u0] * (1 - du) + image[v0 + 1, u0 + 1] * du
    return top * (1 - dv) + bottom * dv, inside


def crop_intrinsics(K, corners):
    """K [..., 3, 3] of a crop whose top-left pixel is (row, column) `corners` [..., 2]."""
    corners = jnp.asarray(corners, K.dtype)
    return K.at[..., 0, 2].add(-corners[..., 1]).at[..., 1, 2].add(-corners[..., 0])


def warp_views(depth, views, K, rel_poses, corner):
    """The views [V, Hf, Wf, 3] warped into the keyframe crop by its depth [H, W] (> 0):
    ([V, H, W, 3], inside [V, H, W]). K [3, 3] of the full images, rel_poses [V, 4, 4] =
    T_{view<-keyframe}, corner (row, column) of the crop in the full keyframe."""
    points = backproject(depth, crop_intrinsics(K, corner))  # [H, W, 3]

    def one(view, pose):
        uv, in_front = project(transform_points(pose[None, None], points), K)
        warped, inside = sample_bilinear(view, uv)
        return warped, inside & in_front

    return jax.vmap(one)(views, rel_poses)


def _unwarped(views, corner, shape):
    """The views' pixels at the keyframe crop's own positions (no motion): [V, H, W, 3]."""
    h, w = shape
    return jax.vmap(lambda v: jax.lax.dynamic_slice(v, (corner[0], corner[1], 0), (h, w, 3)))(views)


def reprojection_error(depth, image, views, K, rel_poses, corner, view_valid=None):
    """(error [H, W], used [H, W]) of one keyframe crop: the minimum over views of
    `photometric_error(warped view, keyframe)`, used where some view sees the pixel and the
    minimum is below the unwarped views' minimum (Monodepth2's auto-mask: a pixel that a view
    matches as well without moving (static camera, textureless or moving with the camera)
    says nothing about depth). `view_valid` [V] (optional) leaves padded views out of both
    minima."""
    warped, inside = warp_views(depth, views, K, rel_poses, corner)
    if view_valid is not None:
        inside = inside & view_valid[:, None, None]
    error = jnp.where(inside, photometric_error(warped, image[None]), OUTSIDE)
    identity = photometric_error(_unwarped(views, corner, depth.shape), image[None])
    if view_valid is not None:  # a padded view is the keyframe itself: its identity error is 0
        identity = jnp.where(view_valid[:, None, None], identity, OUTSIDE)
    best, best_identity = jnp.min(error, axis=0), jnp.min(identity, axis=0)
    used = jnp.any(inside, axis=0) & (best < best_identity)
    return jnp.where(used, best, 0.0), used


def reprojection_loss(depth, image, views, K, rel_poses, corners, view_valid=None):
    """Sum over the batch of the per-keyframe sum of `reprojection_error` over its used pixels,
    normalised by H W (as the DRN's loss: a sum over the batch). depth [B, H, W] > 0, image
    [B, H, W, 3] and views [B, V, Hf, Wf, 3] in [0, 1], K [B, 3, 3], rel_poses [B, V, 4, 4],
    corners [B, 2] int, view_valid [B, V] bool (optional: padded views). Returns (loss, share of
    pixels used)."""
    if view_valid is None:
        view_valid = jnp.ones(rel_poses.shape[:2], bool)
    error, used = jax.vmap(reprojection_error)(depth, image, views, K, rel_poses, corners, view_valid)
    height, width = depth.shape[-2:]
    return jnp.sum(error) / (height * width), jnp.mean(used)


def smoothness_loss(depth, image):
    """Sum over the batch of the mean edge-aware smoothness |d/dx d*| e^(-|d/dx I|) + the same in
    y, d* the inverse depth over its mean per keyframe (Monodepth2). depth [B, H, W] > 0, image
    [B, H, W, 3] in [0, 1]."""
    inverse = 1.0 / depth
    inverse = inverse / jnp.mean(inverse, axis=(-2, -1), keepdims=True)
    total = 0.0
    for axis in (-1, -2):
        grad_d = jnp.abs(jnp.diff(inverse, axis=axis))
        grad_i = jnp.mean(jnp.abs(jnp.diff(image, axis=axis - 1)), axis=-1)
        total = total + jnp.sum(jnp.mean(grad_d * jnp.exp(-grad_i), axis=(-2, -1)))
    return total
