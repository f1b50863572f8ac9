"""A small learned RGB -> surface-normal network (a U-Net, 0.7 M parameters).

The reference takes normals from a 99.5 M-parameter DORN whose weights are not released
(REFERENCE §4); this one is trained here on normals of ground-truth depth
(`jaxmvd.train.normals`). Output: unit normals in the camera frame, facing the camera as
`normals_from_depth`'s.
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax.numpy as jnp

from jaxmvd.models.layers import Conv, norm_partial, resize_bilinear


class _ConvBNReLU(nn.Module):
    features: int
    stride: int = 1
    norm: Callable = norm_partial()

    @nn.compact
    def __call__(self, x, train: bool):
        x = Conv(self.features, 3, self.stride, use_bias=False, name="conv")(x)
        return nn.relu(self.norm(name="bn")(x, use_running_average=not train))


class NormalNet(nn.Module):
    """Encoder of four stride-2 stages, decoder with skip connections back to full resolution.

    image [B, H, W, 3] in [0, 1] (H, W divisible by 16) -> unit normals [B, H, W, 3]."""

    widths: tuple[int, ...] = (24, 48, 96, 128)
    axis_name: str | None = None  # pmap axis for synchronised batch statistics

    @nn.compact
    def __call__(self, image, train: bool = False):
        norm = norm_partial(self.axis_name)
        x = image - 0.5
        skips = []
        for i, w in enumerate(self.widths):
            skips.append(x)
            x = _ConvBNReLU(w, 2, norm, name=f"down{i}_0")(x, train)
            x = _ConvBNReLU(w, 1, norm, name=f"down{i}_1")(x, train)
        for i, (w, skip) in reversed(list(enumerate(zip((16,) + self.widths[:-1], skips)))):
            x = resize_bilinear(x, skip.shape[1:3])
            x = _ConvBNReLU(w, 1, norm, name=f"up{i}")(jnp.concatenate([x, skip], axis=-1), train)
        n = Conv(3, 3, name="out")(x)
        # Guard: eps keeps the normalisation finite where the raw output is 0 (REFERENCE uses 1e-12).
        return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def normal_loss(pred, target):
    """Mean 1 - cos(pred, target) over pixels with a target normal (target = 0 elsewhere).

    1 - cos rather than the angle: acos has an infinite derivative at a perfect fit."""
    valid = (jnp.sum(jnp.abs(target), axis=-1) > 0).astype(pred.dtype)
    cos = jnp.sum(pred * target, axis=-1)
    return jnp.sum(valid * (1.0 - cos)) / jnp.maximum(jnp.sum(valid), 1.0)


def angular_error_deg(pred, target):
    """Per-pixel angle (degrees) between pred and target, NaN where the target is undefined."""
    valid = jnp.sum(jnp.abs(target), axis=-1) > 0
    cos = jnp.clip(jnp.sum(pred * target, axis=-1), -1.0, 1.0)
    return jnp.where(valid, jnp.degrees(jnp.arccos(cos)), jnp.nan)
