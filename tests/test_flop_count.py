"""The benchmarks' FLOP counter (benchmarks/flops.py): exact on convolutions, matmuls and scans,
and counted by the same convention as PyTorch's FlopCounterMode (the reference side)."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.flops import count_flops  # noqa: E402


def _conv(x, k):
    return jax.lax.conv_general_dilated(x, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))


def test_conv_matmul_and_scan_counts():
    x = jnp.zeros((2, 6, 8, 5))
    k = jnp.zeros((3, 3, 5, 7))
    assert count_flops(_conv, x, k) == 2 * (2 * 6 * 8 * 7) * (3 * 3 * 5)
    a, b = jnp.zeros((4, 3, 5)), jnp.zeros((4, 5, 6))
    assert count_flops(lambda a, b: jnp.einsum("bij,bjk->bik", a, b), a, b) == 2 * 4 * 3 * 6 * 5

    def loop(x):  # 9 iterations of a conv inside a jitted scan: counted 9 times
        return jax.lax.scan(lambda c, _: (_conv(c, jnp.ones((3, 3, 5, 5))), None), x, None, length=9)[0]

    assert count_flops(jax.jit(loop), x) == 9 * 2 * (2 * 6 * 8 * 5) * (3 * 3 * 5)


def test_same_convention_as_torch_flop_counter():
    torch = pytest.importorskip("torch")
    from torch.utils.flop_counter import FlopCounterMode

    conv = torch.nn.Conv2d(5, 7, (1, 5), padding=(0, 2))
    linear = torch.nn.Linear(7, 3)
    x = torch.zeros(2, 5, 6, 8)
    with FlopCounterMode(display=False) as counter, torch.inference_mode():
        linear(conv(x).permute(0, 2, 3, 1))
    kernel, weights = jnp.zeros((1, 5, 5, 7)), jnp.zeros((7, 3))
    ours = count_flops(lambda x: _conv(x, kernel) @ weights, jnp.zeros((2, 6, 8, 5)))
    assert ours == counter.get_total_flops() == np.float64(2 * 2 * 6 * 8 * (7 * 5 * 5 + 3 * 7))
