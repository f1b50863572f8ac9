"""Files people use: depth as 16-bit PNG (millimetres) and NPY (metres), uncertainty maps, a
per-keyframe panel, and one coloured point cloud (binary PLY) fused over keyframes."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from jaxmvd.geometry.host import transform, unproject

MM_PER_M = 1000.0
UINT16_MAX = 65535


def _atomic(path: Path, write) -> Path:
    """Write via a temporary file and rename: an interrupted run never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    write(tmp)
    os.replace(tmp, path)
    return path


def write_depth_png(path: Path, depth_m: np.ndarray) -> Path:
    """uint16 PNG in millimetres (0 = no depth; depths beyond 65.535 m saturate)."""
    depth_m = np.nan_to_num(np.asarray(depth_m, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    mm = np.clip(np.round(depth_m * MM_PER_M), 0, UINT16_MAX).astype(np.uint16)

    def write(tmp):
        if not cv2.imwrite(str(tmp), mm):
            raise OSError(f"cannot write {path}")

    return _atomic(path, write)


def read_depth_png(path: Path) -> np.ndarray:
    """Metres from `write_depth_png`'s millimetre PNG."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16:
        raise ValueError(f"{path} is not a 16-bit depth PNG")
    return raw.astype(np.float32) / MM_PER_M


def write_npy(path: Path, array: np.ndarray) -> Path:
    return _atomic(path, lambda tmp: np.save(tmp, np.asarray(array, np.float32)))


def write_colour_map(path: Path, values: np.ndarray, vmax: float, cmap: str = "magma") -> Path:
    """A colour PNG of `values` in [0, vmax] (NaN black)."""
    import matplotlib

    rgba = matplotlib.colormaps[cmap](np.clip(np.nan_to_num(values, nan=0.0) / vmax, 0, 1))
    rgb = (255 * rgba[..., :3]).astype(np.uint8)
    rgb[~np.isfinite(values)] = 0

    def write(tmp):
        if not cv2.imwrite(str(tmp), rgb[..., ::-1]):
            raise OSError(f"cannot write {path}")

    return _atomic(path, write)


def backproject(depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """World points [N, 3] (float64) of the pixels `keep` [H, W] of a z-depth map."""
    return transform(unproject(depth, K)[keep], cam_to_world)


def write_point_cloud(path: Path, points: np.ndarray, colours: np.ndarray, sigma: np.ndarray | None = None,
                      ) -> Path:
    """Binary little-endian PLY: x y z (float32), red green blue (uchar), sigma (float32, metres)."""
    from plyfile import PlyData, PlyElement

    fields = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if sigma is not None:
        fields.append(("sigma", "f4"))
    vertex = np.empty(len(points), dtype=fields)
    for i, axis in enumerate("xyz"):
        vertex[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        vertex[channel] = colours[:, i]
    if sigma is not None:
        vertex["sigma"] = sigma
    data = PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<")
    return _atomic(path, lambda tmp: data.write(str(tmp)))
