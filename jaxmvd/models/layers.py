"""Layers shared by the networks: PyTorch-exact convolutions, norms and resampling."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

# PyTorch's default conv init (kaiming_uniform with a = sqrt(5)) is uniform(+-1/sqrt(fan_in))
# for weights and biases alike; it matters only when training from scratch.
_torch_default = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


class Conv(nn.Module):
    """2-D convolution with PyTorch's symmetric padding (k // 2 by default) and bias.

    Flax's "SAME" puts the extra row/column at the bottom/right for even inputs and stride 2,
    which shifts features against the PyTorch weights (REFERENCE pitfall 11).
    """

    features: int
    kernel: int | tuple[int, int] = 3
    stride: int = 1
    padding: int | tuple[int, int] | None = None
    use_bias: bool = True
    kernel_init: nn.initializers.Initializer = _torch_default

    @nn.compact
    def __call__(self, x):
        kh, kw = (self.kernel, self.kernel) if isinstance(self.kernel, int) else self.kernel
        if self.padding is None:
            ph, pw = kh // 2, kw // 2
        else:
            ph, pw = (self.padding, self.padding) if isinstance(self.padding, int) else self.padding
        fan_in = kh * kw * x.shape[-1]
        bound = 1.0 / jnp.sqrt(fan_in)
        return nn.Conv(
            self.features, (kh, kw), strides=self.stride, padding=((ph, ph), (pw, pw)),
            use_bias=self.use_bias, kernel_init=self.kernel_init,
            bias_init=lambda key, shape, dtype=jnp.float32: nn.initializers.uniform(2 * bound)(
                key, shape, dtype) - bound,
        )(x)


def instance_norm(x, eps: float = 1e-5):
    """InstanceNorm2d(affine=False): per sample and channel over H, W, biased variance."""
    mean = jnp.mean(x, axis=(1, 2), keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=(1, 2), keepdims=True)
    return (x - mean) / jnp.sqrt(var + eps)


def _align_corners_matrix(n_in: int, n_out: int):
    """[n_out, n_in] linear-interpolation weights with source = dst * (in - 1) / (out - 1)."""
    if n_out == 1:
        src = jnp.zeros((1,))
    else:
        src = jnp.arange(n_out, dtype=jnp.float32) * ((n_in - 1) / (n_out - 1))
    lo = jnp.clip(jnp.floor(src), 0, max(n_in - 2, 0)).astype(jnp.int32)
    frac = src - lo
    eye = jnp.eye(n_in, dtype=jnp.float32)
    hi = jnp.minimum(lo + 1, n_in - 1)
    return (1 - frac)[:, None] * eye[lo] + frac[:, None] * eye[hi]


def resize_align_corners(x, size: tuple[int, int]):
    """Bilinear resize of [B, H, W, C] with align_corners=True (REFERENCE pitfall 9)."""
    my = _align_corners_matrix(x.shape[1], size[0])
    mx = _align_corners_matrix(x.shape[2], size[1])
    return jnp.einsum("oh,bhwc,pw->bopc", my, x, mx)
