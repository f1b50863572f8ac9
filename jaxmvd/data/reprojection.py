"""Keyframe pixels moved into another view by depth and relative pose, on the host (NumPy):
the warps behind the pose checks (`jaxmvd.inference.checks`) and the photometric sanity check
of a sample (`jaxmvd.data.sample.photometric_error`)."""

from __future__ import annotations

import cv2
import numpy as np

from jaxmvd.geometry.host import transform, unproject

MIN_PIXELS = 200  # fewer scored pixels than this: the hypothesis leaves the view (error = inf)


def project(depth, K, rel):
    """Keyframe pixels with depth, moved into the view: (u, v, z) [H, W] each and a validity mask.

    rel = T_{view<-key}; pixels without depth, behind the view camera or outside its image are
    invalid."""
    height, width = depth.shape
    pts = transform(unproject(depth, K), rel)
    z = pts[..., 2]
    ok = (depth > 0) & (z > 1e-3)  # guard: points behind or at the view camera
    proj = pts / np.where(ok, z, 1.0)[..., None] @ np.asarray(K, np.float64).T
    pu, pv = proj[..., 0], proj[..., 1]
    ok &= (pu >= 0) & (pu <= width - 1) & (pv >= 0) & (pv <= height - 1)
    return pu, pv, z, ok


def photometric(image_key, image_view, depth_key, K, rel) -> float:
    """Mean |RGB| (0-255) of the view warped into the keyframe by depth and pose."""
    pu, pv, _, ok = project(depth_key, K, rel)
    if ok.sum() < MIN_PIXELS:
        return float("inf")
    warped = cv2.remap(image_view, pu.astype(np.float32), pv.astype(np.float32), cv2.INTER_LINEAR)
    return float(np.mean(np.abs(warped[ok] - image_key[ok])))


def geometric(depth_key, depth_view, K, rel) -> float:
    """Median relative disagreement between reprojected keyframe depth and the view's depth."""
    pu, pv, z, ok = project(depth_key, K, rel)
    iu = np.round(pu).astype(int).clip(0, depth_key.shape[1] - 1)
    iv = np.round(pv).astype(int).clip(0, depth_key.shape[0] - 1)
    d_view = depth_view[iv, iu]
    ok &= d_view > 0
    if ok.sum() < MIN_PIXELS:
        return float("inf")
    return float(np.median(np.abs(z[ok] - d_view[ok]) / d_view[ok]))
