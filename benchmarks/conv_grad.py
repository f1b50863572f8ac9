"""Training steps with and without per-tap kernel gradients (`layers.conv_tap_kernel_grad`).

    python benchmarks/conv_grad.py [--repeats 3] [--sizes 120x160 240x320] [--drn]

RAFT-small's gradient (forward and backward; batch 4, 6 iterations, mean |flow| of every
iteration as the loss) with XLA:CPU's own kernel gradients everywhere (`TAP_GRAD_MAX_PIXELS =
0`) and with RAFT's default (per tap up to 60x80 output pixels, XLA's above). With --drn, the
DRN's whole training step (K = 5, batch 2, 240x320, Adam) with its default (XLA's) and with
per-tap gradients forced on (`TAP_GRAD_DEFAULT`), which is why the DRN leaves them off.
Medians; both settings compiled in the same process and timed interleaved.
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

import jaxmvd.models.layers as layers  # noqa: E402
from jaxmvd.models import RAFT  # noqa: E402

DEFAULT = layers.TAP_GRAD_MAX_PIXELS


def raft_step(size):
    model = RAFT("small")
    x = jnp.asarray(np.random.default_rng(0).uniform(0, 255, (4, *size, 3)), jnp.float32)
    variables = jax.jit(lambda key: model.init(key, x[:1], x[:1], iters=1))(jax.random.key(0))
    stats = {k: v for k, v in variables.items() if k != "params"}

    def loss(params):
        flows, _ = model.apply({"params": params, **stats}, x, x[::-1], iters=6, train=True,
                               mutable=["batch_stats"])
        return jnp.mean(jnp.abs(flows))

    return jax.jit(jax.grad(loss)), (variables["params"],)


def drn_step():
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from drn import train_step_setup

    return train_step_setup("surrogate", (240, 320), 5, batch_size=2)


def compiled_with(limit, make, force=False):
    """Trace and compile with TAP_GRAD_MAX_PIXELS = limit (and, with `force`, per-tap gradients
    for every network's convolutions); both are read when fast_conv is traced."""
    layers.TAP_GRAD_MAX_PIXELS, layers.TAP_GRAD_DEFAULT = limit, force
    try:
        fn, args = make()
        t = time.perf_counter()
        compiled = fn.lower(*args).compile()
        return compiled, args, time.perf_counter() - t
    finally:
        layers.TAP_GRAD_MAX_PIXELS, layers.TAP_GRAD_DEFAULT = DEFAULT, False


def timed_pair(name, runs, repeats):
    """Interleaved medians of two compiled steps; one markdown row."""
    times = {k: [] for k in runs}
    for fn, args, _ in runs.values():
        jax.block_until_ready(fn(*args))
    for _ in range(repeats):
        for k, (fn, args, _) in runs.items():
            t = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[k].append(time.perf_counter() - t)
    (a, ta), (b, tb) = [(k, statistics.median(v)) for k, v in times.items()]
    print(f"| {name} | {ta:.2f} | {tb:.2f} | {ta / tb:.2f} | {runs[a][2]:.0f} / {runs[b][2]:.0f} |",
          flush=True)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sizes", nargs="+", default=["120x160", "240x320"])
    parser.add_argument("--drn", action="store_true")
    args = parser.parse_args()
    print(f"per-tap limit: {DEFAULT} output pixels; {jax.devices()[0].platform}, median of {args.repeats}\n")
    print("| training step | XLA kernel gradients (s) | per-tap (s) | XLA / per-tap | compile (s) |")
    print("|---|---|---|---|---|")
    for text in args.sizes:
        size = tuple(int(v) for v in text.split("x"))
        make = lambda size=size: raft_step(size)  # noqa: E731
        timed_pair(f"RAFT-small, batch 4, {size[0]}x{size[1]}, 6 iterations",
                   {"XLA": compiled_with(0, make), "per tap": compiled_with(DEFAULT, make)}, args.repeats)
    if args.drn:
        timed_pair("DRN (reference width), K = 5, batch 2, 240x320; per tap forced on",
                   {"XLA": compiled_with(DEFAULT, drn_step),
                    "per tap": compiled_with(DEFAULT, drn_step, True)},
                   args.repeats)


if __name__ == "__main__":
    main()
