"""RAFT inference time per image pair: jaxmvd (jitted) vs torchvision, plus OpenCV DIS.

    python benchmarks/raft.py [--repeats 7] [--size 240 320] [--memory]

Same random weights for both (torchvision weights=None, converted with from_torch_state_dict),
12 iterations, batch 1, the same thread count for XLA and torch. Prints a table with medians
and the ratio jaxmvd / torchvision; compile time is reported apart. --memory adds the peak
XLA memory (temporaries, arguments) of one jaxmvd inference at 480x640.
Goal: ratio <= 1.0 for both variants, <= 0.75 ideally.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _run_jax(compiled, variables, im1, im2):
    import jax

    return jax.block_until_ready(compiled(variables, im1, im2))


def _median(fn, repeats):
    import numpy as np

    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def bench(size, repeats, iters):
    import cv2
    import jax
    import numpy as np
    import torch
    from torchvision.models.optical_flow import raft_large, raft_small

    from jaxmvd.models import RAFT
    from jaxmvd.models.raft import from_torch_state_dict

    threads = os.cpu_count()
    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    h, w = size
    im1 = rng.uniform(0, 255, (1, h, w, 3)).astype(np.float32)
    im2 = np.roll(im1, (2, 3), axis=(1, 2))
    t1 = torch.from_numpy(im1).permute(0, 3, 1, 2) / 127.5 - 1
    t2 = torch.from_numpy(im2).permute(0, 3, 1, 2) / 127.5 - 1
    rows = []
    for name, ctor in (("large", raft_large), ("small", raft_small)):
        torch.manual_seed(0)
        tm = ctor(weights=None).eval()
        variables = from_torch_state_dict(tm.state_dict(), name)
        fn = jax.jit(lambda v, a, b, name=name: RAFT(name).apply(v, a, b, iters=iters))
        start = time.perf_counter()
        compiled = fn.lower(variables, im1, im2).compile()
        compile_s = time.perf_counter() - start
        jax.block_until_ready(compiled(variables, im1, im2))
        with torch.inference_mode():
            tm(t1, t2, num_flow_updates=iters)
            # Interleaved, so that drift in machine load hits both sides alike.
            ours, theirs = [], []
            for _ in range(repeats):
                ours.append(_median(functools.partial(_run_jax, compiled, variables, im1, im2), 1))
                theirs.append(_median(functools.partial(tm, t1, t2, num_flow_updates=iters), 1))
            ours, theirs = float(np.median(ours)), float(np.median(theirs))
        rows.append((name, compile_s, ours, theirs))
    g1 = cv2.cvtColor(im1[0].astype(np.uint8), cv2.COLOR_RGB2GRAY)
    g2 = cv2.cvtColor(im2[0].astype(np.uint8), cv2.COLOR_RGB2GRAY)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    dis_s = _median(lambda: dis.calc(g1, g2, None), repeats)
    return rows, dis_s, threads


def peak_memory(variant, size, iters):
    """XLA's buffer assignment for one jitted inference: (temporaries, arguments + outputs), MiB.

    The compiled executable's memory analysis is exact for what XLA allocates (peak
    temporaries live at once), unlike process RSS, which the allocator's caching blurs.
    """
    import jax
    import jax.numpy as jnp

    from jaxmvd.models import RAFT

    model = RAFT(variant)
    x = jnp.zeros((1, *size, 3))
    variables = model.init(jax.random.key(0), x[:, :64, :64], x[:, :64, :64], iters=1)
    fn = jax.jit(lambda v, a, b: model.apply(v, a, b, iters=iters))
    stats = fn.lower(variables, x, x).compile().memory_analysis()
    mib = 1024.0**2
    return stats.temp_size_in_bytes / mib, (stats.argument_size_in_bytes + stats.output_size_in_bytes) / mib


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--iters", type=int, default=12)
    parser.add_argument("--size", type=int, nargs=2, default=(240, 320))
    parser.add_argument("--memory", action="store_true")
    args = parser.parse_args()
    rows, dis_s, threads = bench(tuple(args.size), args.repeats, args.iters)
    h, w = args.size
    print(f"RAFT inference, batch 1, {h}x{w}, {args.iters} iterations, {threads} threads, "
          f"median of {args.repeats}")
    print("| variant | jaxmvd compile (s) | jaxmvd (ms) | torchvision (ms) | jaxmvd / torchvision |")
    print("|---|---|---|---|---|")
    for name, compile_s, ours, theirs in rows:
        print(f"| {name} | {compile_s:.1f} | {ours * 1e3:.0f} | {theirs * 1e3:.0f} | {ours / theirs:.2f} |")
    print(f"| OpenCV DIS (medium) | - | {dis_s * 1e3:.1f} | - | - |")
    if args.memory:
        for variant in ("large", "small"):
            temp, io = peak_memory(variant, (480, 640), args.iters)
            print(f"jaxmvd RAFT-{variant} at 480x640, {args.iters} iterations: peak XLA temporaries "
                  f"{temp:.0f} MiB + arguments/outputs {io:.0f} MiB")
    print(json.dumps({n: {"ours_ms": o * 1e3, "torchvision_ms": t * 1e3} for n, _, o, t in rows}))


if __name__ == "__main__":
    main()
