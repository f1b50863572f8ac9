"""Whole-keyframe inference: jaxmvd's one jitted function against the reference's way.

    python benchmarks/pipeline.py [--repeats 3] [--views 4] [--k 5] [--iters 12] [--json OUT]

One keyframe of the embedded sample with 4 views at 240x320, RAFT-large with 12 iterations,
the reference DRN (surrogate IRM, K = 5), with and without flip TTA; the same random weights on
both sides (torchvision `raft_large(weights=None)` and the PyTorch build of the reference DRN,
converted with `from_torch_state_dict` / `from_reference_state_dict`).

- jaxmvd: `jaxmvd.pipeline.make_keyframe_predictor`: all views' flows in one RAFT call sharing
  the keyframe's feature and context encodings, triangulation, normals of the triangulated
  depth and the DRN, one XLA executable. Compile time apart; peak memory from XLA's buffer
  analysis (temporaries; arguments and outputs apart).
- reference: torchvision RAFT pair by pair (3 passes per pair with flip TTA), then the
  triangulation and normals (jaxmvd's jitted code: the reference's is NumPy/PyTorch and takes
  a few ms either way), then the PyTorch DRN; same thread count, timings interleaved.

Goal: jaxmvd <= 0.6x the reference path. Medians of --repeats runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the PyTorch build of the reference DRN

MIB = 2.0 ** 20


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--k", type=int, default=5)
    parser.add_argument("--iters", type=int, default=12)
    parser.add_argument("--size", type=int, nargs=2, default=(240, 320))
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    import jax
    import jax.numpy as jnp
    import numpy as np
    import torch
    from torch.utils.flop_counter import FlopCounterMode
    from torch_drn_reference import ReferenceDRN, randomised
    from torchvision.models.optical_flow import raft_large

    from benchmarks.flops import count_flops
    from jaxmvd.data import EMBEDDED_SAMPLE, build_sample, open_sequence
    from jaxmvd.geometry import triangulate
    from jaxmvd.models import DRN, RAFT
    from jaxmvd.models.drn import from_reference_state_dict
    from jaxmvd.models.raft import from_torch_state_dict
    from jaxmvd.pipeline import DEPTH_RANGE, RaftFlow, post_settings
    from jaxmvd.pipeline.keyframe import make_keyframe_predictor
    from jaxmvd.pipeline.normals import keyframe_normals

    threads = os.cpu_count()
    torch.set_num_threads(threads)
    size = tuple(args.size)
    seq = open_sequence(EMBEDDED_SAMPLE)
    ref = 100
    offsets = [o for o in (-2, -1, 1, 2, -3, 3, -4, 4)][: args.views]
    sample = build_sample(seq, ref, [ref + o for o in offsets], size)
    images, K, rel = sample["images"], sample["K"], sample["rel_poses"]

    torch.manual_seed(0)
    t_raft = raft_large(weights=None).eval()
    t_drn = randomised(ReferenceDRN())
    raft = RaftFlow(RAFT("large"), from_torch_state_dict(t_raft.state_dict(), "large"), args.iters)
    drn = DRN(irm="surrogate", iterations=args.k, config="reference")
    drn_variables = from_reference_state_dict({k: v.detach().numpy() for k, v in t_drn.state_dict().items()})

    # --- the reference path -----------------------------------------------------------------
    @jax.jit
    def tri_normals(flows, K, rel):
        tri = triangulate(flows, K, rel, DEPTH_RANGE)
        return tri, keyframe_normals("tri_depth", None, tri.depth[None], K[None])[0]

    timg = torch.from_numpy(images).permute(0, 3, 1, 2) / 127.5 - 1.0

    def torch_flow(a, b):
        return t_raft(a, b, num_flow_updates=args.iters)[-1]

    def reference(flip: bool):
        with torch.inference_mode():
            flows = []
            for v in range(1, len(timg)):
                a, b = timg[:1], timg[v:v + 1]
                f = torch_flow(a, b)
                if flip:
                    fv = torch_flow(a.flip(2), b.flip(2)).flip(2) * torch.tensor([1.0, -1.0]).view(1, 2, 1, 1)
                    fh = torch_flow(a.flip(3), b.flip(3)).flip(3) * torch.tensor([-1.0, 1.0]).view(1, 2, 1, 1)
                    f = (f + fv + fh) / 3
                flows.append(f[0].permute(1, 2, 0).numpy())
            tri, normals = jax.block_until_ready(tri_normals(np.stack(flows), K, rel))
            image = torch.from_numpy(images[:1] / 255.0).permute(0, 3, 1, 2).float()
            depth = torch.from_numpy(np.asarray(tri.depth))[None, None]
            conf = torch.from_numpy(np.stack([np.asarray(tri.residual), np.asarray(tri.sqrt_hessian)]))[None]
            nrm = torch.from_numpy(np.asarray(normals)).permute(2, 0, 1)[None]
            depths, _ = t_drn(image, nrm, depth, conf, args.k)
            return depths[-1]

    rows = {}
    for flip in (False, True):
        predict = make_keyframe_predictor(drn, drn_variables, raft, flip=flip)
        jargs = (drn_variables, raft.variables, jnp.asarray(images), jnp.asarray(K), jnp.asarray(rel),
                 post_settings())
        t = time.perf_counter()
        compiled = predict.jitted.lower(*jargs).compile()
        compile_s = time.perf_counter() - t
        memory = compiled.memory_analysis()
        ours_depth = np.asarray(compiled(*jargs)["depth"][-1])
        theirs_depth = reference(flip)[0, 0].numpy()  # also the warm-up
        # The two paths compute the same thing: their refined depths agree (float32 round-off
        # through 12 RAFT iterations, the triangulation and K DRN steps).
        agree = float(np.median(np.abs(ours_depth - theirs_depth)))
        # Work done, counted alike on both sides (2 per multiply-add of every conv and matmul):
        # the ratio of FLOPs is the time ratio that equal arithmetic speed would give.
        ours_gflop = count_flops(predict.jitted, *jargs) / 1e9
        with FlopCounterMode(display=False) as counter:
            reference(flip)
        theirs_gflop = counter.get_total_flops() / 1e9
        ours, theirs = [], []
        for _ in range(args.repeats):  # interleaved: drift in machine load hits both alike
            t = time.perf_counter()
            jax.block_until_ready(compiled(*jargs))
            ours.append(time.perf_counter() - t)
            t = time.perf_counter()
            reference(flip)
            theirs.append(time.perf_counter() - t)
        rows["flip" if flip else "plain"] = {
            "jaxmvd_s": statistics.median(ours), "reference_s": statistics.median(theirs),
            "ratio": statistics.median(ours) / statistics.median(theirs), "compile_s": compile_s,
            "peak_temp_mib": memory.temp_size_in_bytes / MIB,
            "args_outputs_mib": (memory.argument_size_in_bytes + memory.output_size_in_bytes) / MIB,
            "median_abs_depth_difference_m": agree,
            "jaxmvd_gflop": ours_gflop, "reference_gflop": theirs_gflop,
            "flop_ratio": ours_gflop / theirs_gflop,
            "jaxmvd_gflop_per_s": ours_gflop / statistics.median(ours),
            "reference_gflop_per_s": theirs_gflop / statistics.median(theirs),
        }
        print(f"{'flip' if flip else 'plain'}: {rows['flip' if flip else 'plain']}", flush=True)

    h, w = size
    print(f"\nWhole keyframe, {len(images) - 1} views, {h}x{w}, RAFT-large {args.iters} iterations, "
          f"reference DRN K = {args.k}, {threads} threads, median of {args.repeats}")
    print("| flip TTA | jaxmvd (s) | reference path (s) | jaxmvd / reference | jaxmvd compile (s) | "
          "peak XLA temporaries (MiB) | GFLOP jaxmvd / reference (ratio) | GFLOP/s jaxmvd / reference |")
    print("|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {'yes' if name == 'flip' else 'no'} | {r['jaxmvd_s']:.2f} | {r['reference_s']:.2f} | "
              f"{r['ratio']:.2f} | {r['compile_s']:.1f} | {r['peak_temp_mib']:.0f} | "
              f"{r['jaxmvd_gflop']:.0f} / {r['reference_gflop']:.0f} ({r['flop_ratio']:.2f}) | "
              f"{r['jaxmvd_gflop_per_s']:.0f} / {r['reference_gflop_per_s']:.0f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
