"""A 3x3 convolution's kernel gradient: XLA:CPU's transposed convolution against one matrix
product per kernel tap (`jaxmvd.models.layers.conv_tap_kernel_grad`), across resolutions.

    python benchmarks/conv_grad.py [--repeats 10]

For each shape (batch, H, W, Cin -> Cout; the RAFT update block's and the DRN's levels), the
median time of the forward pass, of XLA's kernel gradient and of the per-tap one, and their
GFLOP/s (the kernel gradient does as many multiply-adds as the forward pass). Chooses
`TAP_GRAD_MAX_PIXELS`: the per-tap gradient is used up to that many output pixels per image.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxmvd.models.layers import _lax_conv, conv_tap_kernel_grad  # noqa: E402

SHAPES = [  # (batch, H, W, Cin, Cout)
    (4, 15, 20, 82, 96), (4, 15, 20, 128, 96), (4, 30, 40, 256, 192), (2, 30, 40, 256, 256),
    (2, 60, 80, 128, 128), (2, 60, 80, 64, 64), (2, 120, 160, 64, 64), (2, 240, 320, 32, 32),
]


def median_time(fn, *args, repeats):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    pad, strides = ((1, 1), (1, 1)), (1, 1)
    print("| batch x H x W, Cin -> Cout | forward (ms) | XLA kernel grad (ms) | per-tap kernel grad (ms) "
          "| XLA / per-tap |")
    print("|---|---|---|---|---|")
    rng = np.random.default_rng(0)
    for b, h, w, ci, co in SHAPES:
        x = jnp.asarray(rng.standard_normal((b, h, w, ci)), jnp.float32)
        k = jnp.asarray(rng.standard_normal((3, 3, ci, co)), jnp.float32)
        dy = jnp.asarray(rng.standard_normal((b, h, w, co)), jnp.float32)
        forward = jax.jit(lambda x, k: _lax_conv(x, k, strides, pad))
        xla = jax.jit(lambda x, k, dy: jax.vjp(lambda k: _lax_conv(x, k, strides, pad), k)[1](dy)[0])
        taps = jax.jit(lambda x, k, dy: jax.vjp(lambda k: conv_tap_kernel_grad(x, k, strides, pad), k)[1](
            dy)[0])
        diff = float(jnp.max(jnp.abs(xla(x, k, dy) - taps(x, k, dy))) / jnp.max(jnp.abs(xla(x, k, dy))))
        assert diff < 1e-5, diff  # the same gradient, up to float32 summation order
        t_f, t_x, t_t = (median_time(forward, x, k, repeats=args.repeats),
                         median_time(xla, x, k, dy, repeats=args.repeats),
                         median_time(taps, x, k, dy, repeats=args.repeats))
        gflop = 2 * b * h * w * 9 * ci * co / 1e9
        print(f"| {b}x{h}x{w}, {ci} -> {co} | {1e3 * t_f:.1f} ({gflop / t_f:.0f} GFLOP/s) | "
              f"{1e3 * t_x:.1f} ({gflop / t_x:.0f}) | {1e3 * t_t:.1f} ({gflop / t_t:.0f}) | "
              f"{t_x / t_t:.2f} |", flush=True)


if __name__ == "__main__":
    main()
