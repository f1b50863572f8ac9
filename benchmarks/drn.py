"""DRN speed and memory per IRM variant at 240x320 (batch 1, jitted, CPU by default).

    python benchmarks/drn.py [--repeats 5] [--variants surrogate grad grad_fo solver none]
                             [--train-k 1 3 5 7] [--train-variants surrogate grad] [--batch B]
    python benchmarks/drn.py --torch --variants --train-k 5 --train-variants surrogate \
        --checkpointing no --batch 2 --torch-train-k 5 --k 5    # the training step against PyTorch

1. Inference with K = 7: compile time apart, median run time.
2. One training step (forward + backward of the Laplace refinement loss, Adam update) for
   K in --train-k, with and without `jax.checkpoint` of the IRM step: median time and the peak
   memory XLA plans for it (temporaries; arguments and outputs apart), from its buffer analysis.
Prints markdown tables; --json writes the numbers. The whole default run takes ~15 min on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxmvd.models import DRN  # noqa: E402
from jaxmvd.models.irm import VARIANTS  # noqa: E402
from jaxmvd.train import create_train_state, drn_optimizer, make_drn_train_step  # noqa: E402

MIB = 2.0 ** 20


def inputs(size, batch=1, seed=0):
    rng = np.random.default_rng(seed)
    h, w = size
    depth = rng.uniform(0.5, 4.0, (batch, h, w, 1)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.2] = 0.0
    return (jnp.asarray(rng.uniform(size=(batch, h, w, 3)), jnp.float32),
            jnp.asarray(rng.normal(size=(batch, h, w, 3)), jnp.float32),
            jnp.asarray(depth), jnp.asarray(np.abs(rng.normal(size=(batch, h, w, 2))), jnp.float32))


def timed(fn, *args, repeats):
    jax.block_until_ready(fn(*args))  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_inference(irm, size, k, repeats, width="reference"):
    model = DRN(irm=irm, iterations=k, config=width)
    args = inputs(size)
    variables = jax.jit(model.init)(jax.random.key(0), *args)
    t = time.perf_counter()
    compiled = jax.jit(model.apply).lower(variables, *args).compile()
    compile_s = time.perf_counter() - t
    return compile_s, timed(compiled, variables, *args, repeats=repeats)


def train_step_setup(irm, size, k, remat=False, batch_size=1, width="reference"):
    """(jitted DRN train step, (train state, batch)) on random inputs; the state is not donated,
    so that it can be reused across repeats."""
    model = DRN(irm=irm, iterations=k, remat=remat, config=width)
    image, normals, depth, confidence = inputs(size, batch_size)
    gt = jnp.asarray(np.random.default_rng(1).uniform(0.5, 4.0, (batch_size, *size)), jnp.float32)
    batch = {"image": image, "normals": normals, "tri_depth": depth, "confidence": confidence,
             "gt_depth": gt}
    variables = jax.jit(model.init)(jax.random.key(0), image, normals, depth, confidence)
    optimizer = drn_optimizer()
    step = make_drn_train_step(model, optimizer, donate=False)
    return step, (create_train_state(variables, optimizer), batch)


def bench_train(irm, size, k, remat, repeats, batch_size=1, width="reference"):
    step, (state, batch) = train_step_setup(irm, size, k, remat, batch_size, width)
    t = time.perf_counter()
    compiled = step.lower(state, batch).compile()
    compile_s = time.perf_counter() - t
    mem = compiled.memory_analysis()
    seconds = timed(lambda: compiled(state, batch)[1]["loss"], repeats=repeats)
    return compile_s, seconds, mem.temp_size_in_bytes / MIB, (mem.argument_size_in_bytes
                                                               + mem.output_size_in_bytes) / MIB


def bench_torch_reference(size, k, repeats, threads, train_k=None, batch_size=1):
    """The PyTorch build of the reference DRN (tests/torch_drn_reference.py): inference with K
    (batch 1) and one Adam training step with train_k (default K) at `batch_size`, for scale."""
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from torch_drn_reference import ReferenceDRN

    torch.set_num_threads(threads)
    model = ReferenceDRN().eval()
    image, normals, depth, confidence = (torch.from_numpy(np.array(x)).permute(0, 3, 1, 2)
                                         for x in inputs(size))
    train_k = k if train_k is None else train_k
    batch = [torch.from_numpy(np.array(x)).permute(0, 3, 1, 2) for x in inputs(size, batch_size)]
    gt = np.random.default_rng(1).uniform(0.5, 4.0, (batch_size, 1, *size)).astype(np.float32)
    gt = torch.from_numpy(gt)

    def infer():
        with torch.no_grad():
            model(image, normals, depth, confidence, k)

    optimizer = torch.optim.Adam(model.parameters(), 1e-4)

    def train_step():
        depths, log_scales = model(*batch, train_k)
        loss = sum(1.2 ** -(train_k - i) * ((d - gt).abs() * torch.exp(-u) + u).sum() / (size[0] * size[1])
                   for i, (d, u) in enumerate(zip(depths, log_scales)))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    def median(fn, n):
        fn()
        times = []
        for _ in range(n):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return statistics.median(times)

    inference = median(infer, repeats)
    model.train()
    return inference, median(train_step, max(2, repeats // 2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--size", type=int, nargs=2, default=(240, 320))
    parser.add_argument("--k", type=int, default=7, help="IRM steps at inference")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS))
    parser.add_argument("--train-k", type=int, nargs="*", default=[1, 3, 5, 7])
    parser.add_argument("--train-variants", nargs="*", default=["surrogate", "grad"])
    parser.add_argument("--checkpointing", nargs="+", default=["no", "yes"], choices=["no", "yes"],
                        help="train rows without / with jax.checkpoint of the IRM step")
    parser.add_argument("--torch", action="store_true",
                        help="also time the PyTorch build of the reference (surrogate), same threads")
    parser.add_argument("--batch", type=int, default=1, help="batch size of the training steps")
    parser.add_argument("--width", default="reference", choices=("tiny", "small", "reference"),
                        help="DRN widths (jaxmvd.models.drn.CONFIGS); the PyTorch row is the reference's")
    parser.add_argument("--torch-train-k", type=int, help="K of the PyTorch training step (default --k)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    size = tuple(args.size)
    print(f"device: {jax.devices()[0].device_kind} x{jax.device_count()}, {args.width} DRN at "
          f"{size[0]}x{size[1]}, inference "
          f"batch 1, training batch {args.batch}, median of {args.repeats}")
    results = {"inference": {}, "train": []}
    print("\n| IRM variant | K | compile s | inference ms |\n|---|---|---|---|")
    for irm in args.variants:
        k = 0 if irm == "none" else args.k
        compile_s, seconds = bench_inference(irm, size, args.k, args.repeats, args.width)
        results["inference"][irm] = {"k": k, "compile_s": compile_s, "ms": 1e3 * seconds}
        print(f"| {irm} | {k} | {compile_s:.1f} | {1e3 * seconds:.0f} |", flush=True)
    if args.torch:
        import os

        threads = int(os.environ.get("TORCH_THREADS", os.cpu_count() or 1))
        train_k = args.torch_train_k or args.k
        inf_s, train_s = bench_torch_reference(size, args.k, args.repeats, threads, train_k, args.batch)
        results["torch_reference"] = {"k": args.k, "inference_ms": 1e3 * inf_s, "train_step_s": train_s,
                                      "train_k": train_k, "batch": args.batch, "threads": threads}
        print(f"| PyTorch reference (surrogate, {threads} threads) | {args.k} | - | {1e3 * inf_s:.0f} |")
        print(f"PyTorch reference train step (K = {train_k}, batch {args.batch}): {train_s:.2f} s",
              flush=True)
    if args.train_k:
        print("\n| IRM variant | K | checkpointed | compile s | train step s | peak temp MiB "
              "| args+out MiB |")
        print("|---|---|---|---|---|---|---|")
    for irm in args.train_variants:
        for k in args.train_k:
            for remat in [c == "yes" for c in args.checkpointing]:
                compile_s, seconds, temp, io = bench_train(irm, size, k, remat, max(2, args.repeats // 2),
                                                           args.batch, args.width)
                results["train"].append({"irm": irm, "k": k, "remat": remat, "compile_s": compile_s,
                                         "s": seconds, "temp_mib": temp, "io_mib": io})
                print(f"| {irm} | {k} | {'yes' if remat else 'no'} | {compile_s:.1f} | {seconds:.2f} | "
                      f"{temp:.0f} | {io:.0f} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
