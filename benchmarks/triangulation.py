"""Jitted triangulation time per keyframe at 240x320 x 4 views (compile time apart).

    python benchmarks/triangulation.py [--repeats 50]

Goal: under 5 ms per keyframe on the 2-core CPU. Prints the median and quartiles.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxmvd.data import SyntheticSequence, build_sample  # noqa: E402
from jaxmvd.geometry import flow_from_depth, triangulate  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--size", type=int, nargs=2, default=(240, 320))
    parser.add_argument("--views", type=int, default=4)
    args = parser.parse_args()

    seq = SyntheticSequence(num_frames=args.views + 1, size=tuple(args.size), seed=0)
    sample = build_sample(seq, 0, list(range(1, args.views + 1)), tuple(args.size))
    K, rel = jnp.asarray(sample["K"]), jnp.asarray(sample["rel_poses"])
    flows = jax.vmap(flow_from_depth, in_axes=(None, None, 0))(jnp.asarray(sample["gt_depth"]), K, rel)
    flows = flows + jax.random.normal(jax.random.key(0), flows.shape)

    fn = jax.jit(triangulate)
    start = time.perf_counter()
    compiled = fn.lower(flows, K, rel).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(flows, K, rel))
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(flows, K, rel))
        times.append(time.perf_counter() - start)
    q25, med, q75 = np.percentile(np.asarray(times) * 1e3, [25, 50, 75])
    h, w = args.size
    print(f"device: {jax.devices()[0].device_kind}, {jax.device_count()} device(s)")
    print(f"triangulate {h}x{w} x {args.views} views: compile {compile_s * 1e3:.0f} ms; "
          f"run median {med:.2f} ms (IQR {q25:.2f}-{q75:.2f}) over {args.repeats} runs; target < 5 ms")


if __name__ == "__main__":
    main()
