"""Layers shared by the networks: PyTorch-exact convolutions, norms and resampling."""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# PyTorch's default conv init (kaiming_uniform with a = sqrt(5)) is uniform(+-1/sqrt(fan_in))
# for weights and biases alike; it matters only when training from scratch.
_torch_default = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def _torch_bias_init(fan_in: int) -> nn.initializers.Initializer:
    bound = 1.0 / jnp.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return nn.initializers.uniform(2 * bound)(key, shape, dtype) - bound

    return init


_NHWC = ("NHWC", "HWIO", "NHWC")

# With `tap_grad`, output pixels per image up to which the kernel gradient is taken as one
# matrix product per kernel tap (`_tap_conv`) rather than by XLA:CPU. Measured here
# (benchmarks/conv_grad.py): inside RAFT's scanned update block XLA's kernel gradient ran at
# ~3 GFLOP/s at 15x20, 40x slower than its forward pass (RAFT-small's gradient, batch 4:
# 4.3 -> 0.8 s at 120x160, 32 -> 3.2 s at 240x320 with per-tap gradients); the DRN's
# convolutions go to XLA's YNNPACK fusions, whose kernel gradients are fast, and there the
# per-tap products did not pay reliably (1.09x and 0.74x in two runs): off by default.
TAP_GRAD_MAX_PIXELS = 60 * 80
TAP_GRAD_DEFAULT = False  # for convolutions that do not choose (tap_grad=None); read when traced


def _lax_conv(lhs, rhs, strides, padding):
    return jax.lax.conv_general_dilated(lhs, rhs, strides, padding, dimension_numbers=_NHWC)


def _tap_conv(lhs, rhs, strides, padding):
    """The same NHWC x HWIO convolution as a sum of one matrix product per kernel tap: linear in
    the kernel, so its transpose (the kernel gradient) is one [Cin, N] x [N, Cout] product per tap."""
    kh, kw = rhs.shape[:2]
    sy, sx = strides
    x = jnp.pad(lhs, ((0, 0), *padding, (0, 0)))
    ho, wo = (x.shape[1] - kh) // sy + 1, (x.shape[2] - kw) // sx + 1
    out = None
    for i in range(kh):
        for j in range(kw):
            taps = jax.lax.slice(x, (0, i, j, 0), (x.shape[0], i + sy * (ho - 1) + 1, j + sx * (wo - 1) + 1,
                                                   x.shape[3]), (1, sy, sx, 1))
            term = jnp.einsum("bhwc,co->bhwo", taps, rhs[i, j])
            out = term if out is None else out + term
    return out


@functools.partial(jax.custom_jvp, nondiff_argnums=(2, 3))
def conv_tap_kernel_grad(lhs, rhs, strides, padding):
    """`lax.conv_general_dilated` (NHWC x HWIO) whose derivative in the kernel is `_tap_conv`.

    A custom JVP, not a custom VJP: forward mode (jvp, lineax's operators) and every order of
    reverse mode keep working; reverse mode transposes the kernel tangent's per-tap products
    into per-tap kernel gradients. The forward value is XLA's convolution, unchanged."""
    return _lax_conv(lhs, rhs, strides, padding)


@functools.partial(conv_tap_kernel_grad.defjvp, symbolic_zeros=True)
def _conv_tap_kernel_grad_jvp(strides, padding, primals, tangents):
    lhs, rhs = primals
    dlhs, drhs = tangents
    y = _lax_conv(lhs, rhs, strides, padding)
    terms = []
    # Symbolic zeros (an input image, frozen weights) cost nothing: no convolution of zeros.
    if not isinstance(dlhs, jax.custom_derivatives.SymbolicZero):
        terms.append(_lax_conv(dlhs, rhs, strides, padding))
    if not isinstance(drhs, jax.custom_derivatives.SymbolicZero):
        terms.append(_tap_conv(lhs, drhs, strides, padding))
    dy = sum(terms[1:], terms[0]) if terms else jnp.zeros_like(y)
    return y, dy


def fast_conv(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
              dimension_numbers=None, feature_group_count=1, precision=None, tap_grad: bool | None = None):
    """`lax.conv_general_dilated` for NHWC x HWIO, with exact rewrites that XLA:CPU runs
    faster (benchmarks/raft.py, benchmarks/conv_grad.py): a 1x1 convolution is a matrix
    product (on the strided pixels); an output count above 16 that is not a multiple of 16 is
    computed as the next multiple with zero filters and sliced (256 -> 126 at 30x40: 7.1 -> 5.8
    ms); with `tap_grad`, the kernel gradient at low resolution is taken per tap
    (`conv_tap_kernel_grad`)."""
    kh, kw, _, co = rhs.shape
    plain = feature_group_count == 1 and all(
        d is None or tuple(d) == (1, 1) for d in (lhs_dilation, rhs_dilation))
    if plain and (kh, kw) == (1, 1) and tuple(map(tuple, padding)) == ((0, 0), (0, 0)):
        sy, sx = window_strides
        return jnp.einsum("bhwc,co->bhwo", lhs[:, ::sy, ::sx], rhs[0, 0], precision=precision)
    extra = -co % 16 if plain and co > 16 else 0  # grouped convs need co divisible by groups
    if extra:
        rhs = jnp.pad(rhs, ((0, 0), (0, 0), (0, 0), (0, extra)))
    nhwc = jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, dimension_numbers) == \
        jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, _NHWC)
    if tap_grad is None:
        tap_grad = TAP_GRAD_DEFAULT
    if tap_grad and plain and nhwc and precision is None and not isinstance(padding, str):
        pads = tuple((int(a), int(b)) for a, b in padding)
        strides = tuple(int(s) for s in window_strides)
        ho = (lhs.shape[1] + sum(pads[0]) - kh) // strides[0] + 1
        wo = (lhs.shape[2] + sum(pads[1]) - kw) // strides[1] + 1
        if ho * wo <= TAP_GRAD_MAX_PIXELS:
            y = conv_tap_kernel_grad(lhs, rhs, strides, pads)
        else:  # XLA's own kernel gradient is the faster one here
            y = _lax_conv(lhs, rhs, strides, pads)
    else:
        y = jax.lax.conv_general_dilated(
            lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation, rhs_dilation=rhs_dilation,
            dimension_numbers=dimension_numbers, feature_group_count=feature_group_count,
            precision=precision)
    return y[..., :co] if extra else y


def conv2d(x, kernel, bias=None, stride: int = 1, padding: tuple[int, int] | None = None,
           tap_grad: bool | None = None):
    """Functional NHWC convolution with PyTorch's symmetric padding (k // 2 by default)."""
    kh, kw = kernel.shape[:2]
    ph, pw = (kh // 2, kw // 2) if padding is None else padding
    y = fast_conv(x, kernel, (stride, stride), ((ph, ph), (pw, pw)),
                  dimension_numbers=("NHWC", "HWIO", "NHWC"), tap_grad=tap_grad)
    return y if bias is None else y + bias.reshape(1, 1, 1, -1)


class ConvWeights(nn.Module):
    """A convolution's kernel (HWIO) and bias, initialised as PyTorch's, for layers that apply
    slices of one kernel to parts of their input."""

    features: int
    kernel_size: tuple[int, int]
    in_features: int

    def setup(self):
        fan_in = self.kernel_size[0] * self.kernel_size[1] * self.in_features
        self.kernel = self.param("kernel", _torch_default,
                                 (*self.kernel_size, self.in_features, self.features))
        self.bias = self.param("bias", _torch_bias_init(fan_in), (self.features,))

    def __call__(self):
        return self.kernel, self.bias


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
    tap_grad: bool | None = None  # the kernel gradient per tap at low resolution (see fast_conv)

    @nn.compact
    def __call__(self, x):
        kh, kw = (self.kernel, self.kernel) if isinstance(self.kernel, int) else self.kernel
        if self.padding is None:
            ph, pw = kh // 2, kw // 2
        else:
            ph, pw = (self.padding, self.padding) if isinstance(self.padding, int) else self.padding
        return nn.Conv(
            self.features, (kh, kw), strides=self.stride, padding=((ph, ph), (pw, pw)),
            use_bias=self.use_bias, kernel_init=self.kernel_init,
            bias_init=_torch_bias_init(kh * kw * x.shape[-1]),
            conv_general_dilated=functools.partial(fast_conv, tap_grad=self.tap_grad),
        )(x)


def instance_norm(x, eps: float = 1e-5):
    """InstanceNorm2d(affine=False): per sample and channel over H, W, biased variance."""
    mean = jnp.mean(x, axis=(1, 2), keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=(1, 2), keepdims=True)
    return (x - mean) / jnp.sqrt(var + eps)


# The interpolation matrices depend only on the shapes: built with NumPy (float32, as the jnp
# arithmetic they replace) when traced, so that they enter the graph as constants rather than
# as dozens of iota / gather ops per resize for XLA to compile.


def _interpolation_matrix(src: np.ndarray, n_in: int, lo_max: int) -> np.ndarray:
    """[n_out, n_in] linear-interpolation weights for float32 source coordinates `src` [n_out]."""
    lo = np.clip(np.floor(src), 0, lo_max).astype(np.int32)
    frac = (src - lo.astype(np.float32)).astype(np.float32)
    hi = np.minimum(lo + 1, n_in - 1)
    eye = np.eye(n_in, dtype=np.float32)
    return ((1 - frac)[:, None] * eye[lo] + frac[:, None] * eye[hi]).astype(np.float32)


def _align_corners_matrix(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] linear-interpolation weights with source = dst * (in - 1) / (out - 1)."""
    if n_out == 1:
        src = np.zeros((1,), np.float32)
    else:
        src = np.arange(n_out, dtype=np.float32) * np.float32((n_in - 1) / (n_out - 1))
    return _interpolation_matrix(src, n_in, max(n_in - 2, 0))


def resize_align_corners(x, size: tuple[int, int]):
    """Bilinear resize of [B, H, W, C] with align_corners=True (REFERENCE pitfall 9)."""
    my = _align_corners_matrix(x.shape[1], size[0])
    mx = _align_corners_matrix(x.shape[2], size[1])
    return jnp.einsum("oh,bhwc,pw->bopc", my, x, mx)


def _half_pixel_matrix(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] weights of PyTorch's bilinear resize with align_corners=False and no
    anti-aliasing: source = (dst + 0.5) * in / out - 0.5, clamped at 0, edge-replicated."""
    src = (np.arange(n_out, dtype=np.float32) + np.float32(0.5)) * np.float32(n_in / n_out) - np.float32(0.5)
    return _interpolation_matrix(np.maximum(src, np.float32(0.0)), n_in, n_in - 1)


def resize_bilinear(x, size: tuple[int, int], align_corners: bool = False):
    """Bilinear resize of [B, H, W, C] exactly as PyTorch's `F.interpolate(mode="bilinear")`.

    Also for downsampling: no anti-aliasing (jax.image.resize would anti-alias, pitfall 8).
    """
    if align_corners:
        return resize_align_corners(x, size)
    my = _half_pixel_matrix(x.shape[1], size[0])
    mx = _half_pixel_matrix(x.shape[2], size[1])
    return jnp.einsum("oh,bhwc,pw->bopc", my, x, mx)


def norm_partial(axis_name: str | None = None):
    """BatchNorm2d with PyTorch's eps 1e-5 and momentum 0.1 (Flax momentum 0.9), as the
    constructor a network passes down to its blocks (as Flax's ImageNet example does): every
    block's norm then syncs its statistics over `axis_name` under pmap by construction. Call it
    as `norm(name=...)(x, use_running_average=not train)`."""
    return functools.partial(nn.BatchNorm, momentum=0.9, epsilon=1e-5, axis_name=axis_name)


def convex_upsample(x, mask, factor: int):
    """Learned convex upsampling (RAFT): each output pixel is a softmax-weighted mean of the
    3x3 zero-padded neighbourhood of its low-resolution pixel.

    x [B, h, w, C], mask [B, h, w, 9 * factor^2] with channel k * factor^2 + a * factor + b (k the
    row-major 3x3 neighbour, (a, b) the sub-pixel); returns [B, factor h, factor w, C].
    """
    b, h, w, c = x.shape
    weights = jax.nn.softmax(mask.reshape(b, h, w, 9, factor, factor), axis=3)
    padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    neighbours = jnp.stack(
        [padded[:, dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)], axis=3
    )  # [B, h, w, 9, C]
    up = jnp.einsum("bhwkij,bhwkc->bhiwjc", weights, neighbours)
    return up.reshape(b, h * factor, w * factor, c)
