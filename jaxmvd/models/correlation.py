"""RAFT's all-pairs correlation pyramid and its windowed lookup (pure functions).

Lookup semantics are the original's: bilinear sampling in pixel coordinates (align_corners
True), zero outside the volume, and feature channel = level * (2r+1)^2 + a * (2r+1) + b where a
indexes the x offset and b the y offset (REFERENCE §2.2, pitfall 16).

Every tap of a window is the centre plus an integer offset, so all taps share the centre's
bilinear weights: one (2r+2) x (2r+2) patch gather per pixel and four weights replace
(2r+1)^2 separate bilinear samples.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


def correlation_pyramid(
    fmap1: Float[Array, "b h w c"], fmap2: Float[Array, "b h w c"], num_levels: int = 4
) -> list[Float[Array, "n hl wl"]]:
    """All-pairs correlation <f1(p), f2(q)> / sqrt(C), average-pooled 2x2 over q per level.

    Returns one volume per level, [B*h*w, h_l, w_l] (row-major over the query pixels p).
    """
    b, h, w, c = fmap1.shape
    corr = jnp.einsum("bpc,bqc->bpq", fmap1.reshape(b, h * w, c), fmap2.reshape(b, h * w, c),
                      precision=jax.lax.Precision.HIGHEST)
    corr = (corr / jnp.sqrt(jnp.float32(c))).reshape(b * h * w, h, w)
    pyramid = [corr]
    for _ in range(num_levels - 1):
        n, hl, wl = corr.shape
        hl2, wl2 = hl // 2, wl // 2  # floor, as avg_pool2d
        corr = corr[:, : 2 * hl2, : 2 * wl2].reshape(n, hl2, 2, wl2, 2).mean(axis=(2, 4))
        pyramid.append(corr)
    return pyramid


def pad_pyramid(pyramid: list[Array], radius: int) -> list[Array]:
    """Zero-pad each level by 2r+2 so that any clamped window lies wholly in the padding."""
    pad = 2 * radius + 2
    return [jnp.pad(level, ((0, 0), (pad, pad), (pad, pad))) for level in pyramid]


def _lookup_level(padded: Array, coords: Array, radius: int) -> Array:
    """Window features of one padded level at coords [N, 2] = (x, y) -> [N, (2r+1)^2]."""
    pad = 2 * radius + 2
    size = 2 * radius + 2
    x, y = coords[:, 0], coords[:, 1]
    x0, y0 = jnp.floor(x), jnp.floor(y)
    wx, wy = (x - x0)[:, None, None], (y - y0)[:, None, None]
    # Start of the (2r+2)^2 integer patch, clamped into the padded volume (dynamic_slice would
    # wrap negative starts like Python indices). With a padding of 2r+2, a window whose start
    # needed clamping lies wholly outside the volume, and the clamped slice reads only padding:
    # the zeros that the window should read.
    hp, wp = padded.shape[1:]
    start_x = jnp.clip(x0.astype(jnp.int32) - radius + pad, 0, wp - size)
    start_y = jnp.clip(y0.astype(jnp.int32) - radius + pad, 0, hp - size)
    patch = jax.vmap(lambda vol, sy, sx: jax.lax.dynamic_slice(vol, (sy, sx), (size, size)))(
        padded, start_y, start_x
    )
    n = 2 * radius + 1
    window = (
        (1 - wy) * (1 - wx) * patch[:, :n, :n] + (1 - wy) * wx * patch[:, :n, 1:]
        + wy * (1 - wx) * patch[:, 1:, :n] + wy * wx * patch[:, 1:, 1:]
    )  # [N, y offset, x offset]
    return jnp.swapaxes(window, 1, 2).reshape(window.shape[0], n * n)  # x offset outer


def lookup(padded_pyramid: list[Array], coords: Float[Array, "b h w 2"], radius: int) -> Array:
    """Correlation features [B, h, w, levels * (2r+1)^2] around coords (x, y) at level 0."""
    b, h, w, _ = coords.shape
    flat = coords.reshape(b * h * w, 2)
    feats = [
        _lookup_level(level, flat / (2**i), radius) for i, level in enumerate(padded_pyramid)
    ]
    return jnp.concatenate(feats, axis=-1).reshape(b, h, w, -1)
