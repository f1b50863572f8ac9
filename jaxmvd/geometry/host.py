"""NumPy float64 twins of the camera functions, for host-side work on whole frames (resampling
depth into another camera, pose checks, point clouds): no tracing, no float32 round-off.

Pixel (u, v) has its centre at integer coordinates, as everywhere (DESIGN "Conventions").
"""

from __future__ import annotations

import numpy as np


def pixel_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """K^-1 [u, v, 1] of every pixel: [H, W, 3] float64 camera-frame rays with z = 1."""
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64),
                       indexing="ij")
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    return np.linalg.solve(np.asarray(K, np.float64), pixels).T.reshape(height, width, 3)


def unproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points [H, W, 3] (float64, metres) of a z-depth map [H, W]."""
    depth = np.asarray(depth, np.float64)
    return pixel_rays(K, *depth.shape) * depth[..., None]


def transform(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """points [..., 3] mapped by the 4x4 rigid transform `pose` (R p + t)."""
    pose = np.asarray(pose, np.float64)
    return points @ pose[:3, :3].T + pose[:3, 3]
