"""A TSDF volume integrated in JAX from depth maps, their uncertainty, intrinsics and poses.

The volume is a dense grid of voxels (centres at origin + (i + 0.5) * voxel) holding a truncated
signed distance in units of the truncation (1 = in front of the surface, free space, and at
most -1 behind it), its accumulated weight and a colour. A depth map is integrated as in
Curless & Levoy (1996) and Open3D's UniformTSDFVolume: each voxel in front of a camera is
projected to its nearest pixel, the signed distance along the ray is (d - z) times the pixel's
ray length per unit depth, and where it is above -trunc, min(1, sdf / trunc) enters the voxel's
running weighted mean with the pixel's weight (1 for uniform fusion: Open3D's volume exactly;
1 / sigma^2 for sigma-weighted fusion). Keyframes are integrated in a `lax.scan`, one jitted
program that runs unchanged on an accelerator.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxmvd.geometry.host import transform, unproject

# Bytes a voxel costs while integrating: tsdf, weight and colour (5 float32) held, the scan's
# copy of them, and the projection's per-voxel temporaries (measured by XLA at 64^3: see
# `integration_bytes`); the default limit keeps a room at 2 cm within a few GiB.
BYTES_PER_VOXEL = 96
MAX_FUSION_BYTES = 4 * 2**30
VOXEL_PER_DEPTH = 0.01  # default voxel: 1 % of the scene's median depth (2 cm at 2 m)
TRUNC_PER_VOXEL = 4.0  # default truncation: 4 voxels (Open3D's examples use 4-5)
BOUNDS_PERCENTILES = (0.5, 99.5)  # of the back-projected depths, per axis: a few stray points do not
# stretch the volume across the room
SIGMA_FLOOR = 0.005  # sigma-weighted fusion: weights 1 / max(sigma, 0.005 * depth)^2 (a cap)


@dataclass(frozen=True)
class VolumeSpec:
    """Where the volume lies: origin [3] (its corner, world units), voxel size, shape (nx, ny, nz)
    and the truncation distance, all in the poses' units."""

    origin: tuple[float, float, float]
    voxel: float
    shape: tuple[int, int, int]
    trunc: float

    @property
    def num_voxels(self) -> int:
        return int(np.prod(self.shape))

    def centres(self) -> np.ndarray:
        """[nx, ny, nz, 3] world coordinates of the voxel centres (float32)."""
        axes = [self.origin[i] + (np.arange(n) + 0.5) * self.voxel for i, n in enumerate(self.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).astype(np.float32)


def integration_bytes(spec: VolumeSpec) -> int:
    """Memory the integration needs for this volume (BYTES_PER_VOXEL per voxel)."""
    return BYTES_PER_VOXEL * spec.num_voxels


def volume_spec(depths, K, cam_to_world, *, voxel: float | None = None, trunc: float | None = None,
                max_bytes: int = MAX_FUSION_BYTES) -> VolumeSpec:
    """The volume around the keyframes' depths: depths [N, H, W] (0 = none), K [3, 3] (or
    [N, 3, 3]), cam_to_world [N, 4, 4]. Bounds: BOUNDS_PERCENTILES of every back-projected depth
    per axis, padded by the truncation; voxel and truncation default to VOXEL_PER_DEPTH of the
    median depth and TRUNC_PER_VOXEL voxels. A volume that would need more than `max_bytes` is a
    ValueError saying how much it needs and the voxel that would fit."""
    depths = np.asarray(depths, np.float64)
    if depths.ndim != 3:
        raise ValueError(f"depths must be [N, H, W], got {depths.shape}")
    valid = np.isfinite(depths) & (depths > 0)
    if not valid.any():
        raise ValueError("no keyframe has a valid depth to fuse")
    points = np.concatenate([_backproject(d, k, c, v) for d, k, c, v in
                             zip(depths, _per_frame(K, len(depths)), cam_to_world, valid)])
    median = float(np.median(depths[valid]))
    voxel = float(voxel) if voxel is not None else VOXEL_PER_DEPTH * median
    trunc = float(trunc) if trunc is not None else TRUNC_PER_VOXEL * voxel
    if not (voxel > 0 and trunc > 0 and np.isfinite(voxel) and np.isfinite(trunc)):
        raise ValueError(f"voxel ({voxel}) and truncation ({trunc}) must be finite and > 0")
    lo, hi = (np.percentile(points, q, axis=0) for q in BOUNDS_PERCENTILES)
    lo, hi = lo - trunc, hi + trunc
    shape = tuple(int(np.ceil((b - a) / voxel)) for a, b in zip(lo, hi))
    spec = VolumeSpec(tuple(float(x) for x in lo), voxel, shape, trunc)
    needed = integration_bytes(spec)
    if needed > max_bytes:
        fits = voxel * (needed / max_bytes) ** (1 / 3) * 1.01
        extent = " x ".join(f"{b - a:.2f}" for a, b in zip(lo, hi))
        raise ValueError(f"a volume of {extent} (pose units) at voxel {voxel:.4g} is {shape[0]}x{shape[1]}x"
                         f"{shape[2]} voxels and needs {needed / 2**30:.1f} GiB, more than the "
                         f"{max_bytes / 2**30:.1f} GiB allowed: use --voxel {fits:.3g} or larger")
    return spec


def _per_frame(K, n: int) -> np.ndarray:
    K = np.asarray(K, np.float64)
    return np.broadcast_to(K, (n, 3, 3)) if K.ndim == 2 else K


def _backproject(depth, K, cam_to_world, valid, stride: int = 4) -> np.ndarray:
    """World points [M, 3] of every `stride`-th valid pixel (for the bounds)."""
    points = unproject(depth, K)[::stride, ::stride][valid[::stride, ::stride]]
    return transform(points, cam_to_world)


def empty_volume(spec: VolumeSpec) -> dict:
    """tsdf 1 (free), weight 0 (unseen), colour 0, as float32 arrays of the volume's shape."""
    return {"tsdf": jnp.ones(spec.shape, jnp.float32), "weight": jnp.zeros(spec.shape, jnp.float32),
            "colour": jnp.zeros(spec.shape + (3,), jnp.float32)}


def integrate(volume: dict, centres, trunc, depth, weight, colour, K, cam_to_world) -> dict:
    """`volume` with one depth map integrated (traceable; see the module docstring).

    centres [..., 3] voxel centres; depth [H, W] (0 = none); weight [H, W] per-pixel weights
    (0 = left out); colour [H, W, 3]; K [3, 3]; cam_to_world [4, 4]."""
    height, width = depth.shape
    world_to_cam = jnp.linalg.inv(cam_to_world)
    lead = (1,) * (centres.ndim - 1)
    p = centres @ world_to_cam[:3, :3].T + world_to_cam[:3, 3].reshape(lead + (3,))
    z = p[..., 2]
    in_front = z > 0
    z_safe = jnp.where(in_front, z, 1.0)  # guard: voxels behind the camera are never projected
    u_f = p[..., 0] * K[0, 0] / z_safe + K[0, 2] + 0.5
    v_f = p[..., 1] * K[1, 1] / z_safe + K[1, 2] + 0.5
    inside = in_front & (u_f >= 1e-4) & (u_f < width - 1e-4) & (v_f >= 1e-4) & (v_f < height - 1e-4)
    u = jnp.clip(u_f.astype(jnp.int32), 0, width - 1)
    v = jnp.clip(v_f.astype(jnp.int32), 0, height - 1)
    d = depth[v, u]
    w = jnp.where(inside & (d > 0), weight[v, u], 0.0)
    # The signed distance along the ray: the depth difference times the ray's length per unit depth.
    ray = jnp.sqrt(1.0 + ((u - K[0, 2]) / K[0, 0]) ** 2 + ((v - K[1, 2]) / K[1, 1]) ** 2)
    sdf = (d - z) * ray
    w = jnp.where(sdf > -trunc, w, 0.0)
    total = volume["weight"] + w
    safe = jnp.where(total > 0, total, 1.0)  # guard: a voxel never seen keeps its values
    observed = jnp.minimum(1.0, sdf / trunc)
    tsdf = jnp.where(total > 0, (volume["tsdf"] * volume["weight"] + observed * w) / safe, volume["tsdf"])
    rgb = colour[v, u]
    mixed = (volume["colour"] * volume["weight"][..., None] + rgb * w[..., None]) / safe[..., None]
    return {"tsdf": tsdf, "weight": total,
            "colour": jnp.where(total[..., None] > 0, mixed, volume["colour"])}


@jax.jit
def _fuse(volume, centres, trunc, depths, weights, colours, K, cam_to_world):
    def step(vol, frame):
        depth, weight, colour, k, pose = frame
        return integrate(vol, centres, trunc, depth, weight, colour, k, pose), None

    volume, _ = jax.lax.scan(step, volume, (depths, weights, colours, K, cam_to_world))
    return volume


def pixel_weights(depths, sigmas=None, mode: str = "sigma", max_sigma: float | None = None,
                  unknown=None) -> np.ndarray:
    """Per-pixel fusion weights [N, H, W]: `uniform` 1, or `sigma` 1 / max(sigma, SIGMA_FLOOR *
    depth)^2 (scale-free: the floor is relative to the depth; only the weights' ratios matter);
    0 where there is no depth, sigma is above `max_sigma`, or the keyframe's sigma is unknown
    (`unknown` [N] True: nothing was triangulated there)."""
    depths = np.asarray(depths, np.float32)
    valid = np.isfinite(depths) & (depths > 0)
    if mode not in ("sigma", "uniform"):
        raise ValueError(f"fusion weights must be 'sigma' or 'uniform', got {mode!r}")
    if (mode == "sigma" or max_sigma is not None) and sigmas is None:
        raise ValueError("sigma-weighted fusion and --max-sigma need the predicted sigma")
    w = np.ones_like(depths)
    if sigmas is not None:
        sigmas = np.asarray(sigmas, np.float32)
        valid &= np.isfinite(sigmas)
        if mode == "sigma":
            floor = SIGMA_FLOOR * np.where(valid, depths, 1.0)
            w = 1.0 / np.square(np.maximum(np.where(valid, sigmas, 1.0), floor))
            # In units of a median-sigma pixel (1), the unit `extract_mesh`'s min_weight counts in.
            w /= np.median(w[valid]) if valid.any() else 1.0
        if max_sigma is not None:
            valid &= sigmas <= max_sigma
    if unknown is not None:
        valid &= ~np.asarray(unknown, bool)[:, None, None]
    return np.where(valid, w, 0.0).astype(np.float32)


def fuse(depths, K, cam_to_world, weights, colours=None, spec: VolumeSpec | None = None, **spec_kwargs):
    """(volume as NumPy {tsdf, weight, colour}, spec) of keyframes: depths [N, H, W] (0 = none),
    K [3, 3] or [N, 3, 3] at the depth maps' size, cam_to_world [N, 4, 4], weights [N, H, W]
    (`pixel_weights`), colours [N, H, W, 3] in 0..255 (optional). `spec` defaults to
    `volume_spec(depths, K, cam_to_world, **spec_kwargs)`."""
    depths = np.asarray(depths, np.float32)
    n = len(depths)
    if spec is None:
        spec = volume_spec(depths, K, cam_to_world, **spec_kwargs)
    colours = (np.zeros(depths.shape + (3,), np.float32) if colours is None
               else np.asarray(colours, np.float32))
    args = (jnp.asarray(np.where(np.isfinite(depths), depths, 0.0)), jnp.asarray(weights, jnp.float32),
            jnp.asarray(colours), jnp.asarray(_per_frame(K, n), jnp.float32),
            jnp.asarray(cam_to_world, jnp.float32))
    volume = _fuse(empty_volume(spec), jnp.asarray(spec.centres()), jnp.float32(spec.trunc), *args)
    return jax.tree.map(np.asarray, volume), spec
