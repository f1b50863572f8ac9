"""Exact rewrites that make the networks faster: they must give the plain formulas' numbers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import jit_init

from jaxmvd.models.layers import conv2d, conv_tap_kernel_grad, fast_conv
from jaxmvd.models.raft import ConvGRU


def _lax_conv(x, k, stride, pad):
    return jax.lax.conv_general_dilated(x, k, (stride, stride), pad,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


@pytest.mark.parametrize("kernel,cout,stride,size", [
    ((1, 1), 24, 1, (6, 8)),    # 1x1 -> matrix product
    ((1, 1), 24, 2, (7, 9)),    # strided 1x1 on odd sizes -> product on the strided pixels
    ((3, 3), 126, 1, (6, 8)),   # 126 outputs computed as 128 and sliced
    ((3, 3), 2, 1, (6, 8)),     # few outputs: left as they are
    ((1, 5), 32, 1, (6, 8)),
    ((3, 3), 20, 2, (7, 9)),
])
@pytest.mark.parametrize("tap_grad", [False, True])
def test_fast_conv_equals_lax_conv_with_gradients(kernel, cout, stride, size, tap_grad):
    kx, kk, kg = jax.random.split(jax.random.key(0), 3)
    x = jax.random.normal(kx, (2, *size, 5))
    k = jax.random.normal(kk, (*kernel, 5, cout))
    pad = ((kernel[0] // 2,) * 2, (kernel[1] // 2,) * 2)
    ref = _lax_conv(x, k, stride, pad)
    out = fast_conv(x, k, (stride, stride), pad, dimension_numbers=("NHWC", "HWIO", "NHWC"),
                    tap_grad=tap_grad)
    assert out.shape == ref.shape
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)
    probe = jax.random.normal(kg, ref.shape)

    def loss(f):
        return lambda x, k: jnp.sum(probe * f(x, k))

    g_ref = jax.grad(loss(lambda x, k: _lax_conv(x, k, stride, pad)), argnums=(0, 1))(x, k)
    g_out = jax.grad(loss(lambda x, k: fast_conv(x, k, (stride, stride), pad, tap_grad=tap_grad,
                                                 dimension_numbers=("NHWC", "HWIO", "NHWC"))),
                     argnums=(0, 1))(x, k)
    for a, b in zip(g_out, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("kernel,stride", [((3, 3), 1), ((7, 7), 2), ((1, 5), 1)])
def test_per_tap_kernel_gradient_is_the_convolution_derivative(kernel, stride):
    """float64: first and second order reverse mode, forward mode, one argument at a time."""
    with jax.enable_x64(True):
        kx, kk = jax.random.split(jax.random.key(1))
        x = jax.random.normal(kx, (2, 9, 11, 4), jnp.float64)
        k = jax.random.normal(kk, (*kernel, 4, 6), jnp.float64)
        pad = ((kernel[0] // 2,) * 2, (kernel[1] // 2,) * 2)
        ours = lambda x, k: conv_tap_kernel_grad(x, k, (stride, stride), pad)  # noqa: E731
        plain = lambda x, k: _lax_conv(x, k, stride, pad)  # noqa: E731
        np.testing.assert_array_equal(ours(x, k), plain(x, k))  # the forward pass is XLA's
        for f_argnums in ((0, 1), 0, 1):
            def cost(f):
                return lambda x, k: jnp.sum(jnp.sin(f(x, k)))
            for a, b in zip(jax.tree.leaves(jax.grad(cost(ours), f_argnums)(x, k)),
                            jax.tree.leaves(jax.grad(cost(plain), f_argnums)(x, k))):
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)

        def second(f):  # the outer gradient through an inner kernel gradient (the `grad` IRM's shape)
            return lambda x, k: jnp.sum(jax.grad(lambda k: jnp.sum(jnp.sin(f(x, k))))(k) ** 2)

        for a, b in zip(jax.grad(second(ours), (0, 1))(x, k), jax.grad(second(plain), (0, 1))(x, k)):
            np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11)
        t_ours = jax.jvp(ours, (x, k), (x, k))[1]
        np.testing.assert_allclose(t_ours, jax.jvp(plain, (x, k), (x, k))[1], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kernel", [(1, 5), (5, 1), (3, 3)])
def test_gru_with_precomputed_context_equals_the_original_formula(kernel):
    """RAFT's ConvGRU: z, r, q = conv([h, context, motion]) as the original, against the
    rewrite with the context term computed once and the kernels regrouped by input."""
    hidden, context, motion = 8, 6, 10
    keys = jax.random.split(jax.random.key(1), 4)
    h = jnp.tanh(jax.random.normal(keys[0], (1, 7, 9, hidden)))
    ctx = jax.random.normal(keys[1], (1, 7, 9, context))
    m = jax.random.normal(keys[2], (1, 7, 9, motion))
    gru = ConvGRU(hidden, kernel, context, motion)
    variables = jit_init(gru, keys[3], ctx, method=ConvGRU.context_terms)  # creates every kernel
    p = variables["params"]
    terms = gru.apply(variables, ctx, method=ConvGRU.context_terms)
    out = gru.apply(variables, h, m, terms)

    def conv(x, name):
        return conv2d(x, p[name]["kernel"], p[name]["bias"])

    hx = jnp.concatenate([h, ctx, m], axis=-1)
    z = jax.nn.sigmoid(conv(hx, "convz"))
    r = jax.nn.sigmoid(conv(hx, "convr"))
    q = jnp.tanh(conv(jnp.concatenate([r * h, ctx, m], axis=-1), "convq"))
    np.testing.assert_allclose(out, (1 - z) * h + z * q, rtol=1e-5, atol=1e-6)
