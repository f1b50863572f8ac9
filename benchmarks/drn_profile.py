"""Where the DRN training step's time goes on XLA:CPU: a `jax.profiler` trace, grouped.

    python benchmarks/drn_profile.py [--steps 2] [--tap] [--top 12]

Traces the reference DRN's training step (K = 5, batch 2, 240x320, Adam; as `benchmarks/drn.py`)
and attributes the traced op time to groups: convolutions by role (forward or input gradient,
kernel gradient: XLA writes the kernel gradient as a convolution whose window is the whole
feature map) and by shape, and all other fusions by kind. FLOPs of a convolution are
2 x output elements x window x input features (from the optimised HLO), so each group shows
its GFLOP/s (op time: XLA:CPU runs independent ops side by side on its threads, so op times add
up to more than the wall time). Also prints the step's wall time, each XLA thread's busy time,
the convolutions' FLOPs per second of wall time and, for scale, a float32 matrix product's rate.
`--tap` forces per-tap kernel gradients (`layers.TAP_GRAD_DEFAULT`) first. docs/benchmarks.md,
"The DRN training step", has the figures.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import jaxmvd.models.layers as layers  # noqa: E402

RUNTIME = ("ThunkExecutor", "$", "SlinkyThreadPool", "end: ", "ThreadpoolListener", "PjitFunction",
           "CommonPjRt", "ParseArguments", "Handle input", "Wait for", "AllocateOutput", "PythonRef")


def _dims(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v]


def conv_groups(hlo: str) -> dict[str, tuple[str, float]]:
    """{fusion name: (group label, GFLOP)} for every fusion whose computation holds a convolution."""
    bodies = {}
    for m in re.finditer(r"^%?([\w.\-]+) \((.*?)\) -> .*?\{\n(.*?)\n\}", hlo, re.S | re.M):
        bodies[m.group(1)] = m.group(3)
    out = {}
    for m in re.finditer(r"%([\w.\-]+) = \S+ fusion\(.*?calls=%?([\w.\-]+)", hlo):
        body = bodies.get(m.group(2), "")
        conv = re.search(r"= f32\[([\d,]*)\]\S* convolution\(%([\w.\-]+), %([\w.\-]+)\), window=\{size=(\S+)"
                         r"[^}]*\}, dim_labels=(\w+)_", body)
        if not conv:
            continue
        shapes = dict(re.findall(r"%([\w.\-]+) = f32\[([\d,]*)\]", body))
        out_shape, lhs = _dims(conv.group(1)), _dims(shapes.get(conv.group(2), ""))
        window = [int(v) for v in conv.group(4).split("x")]
        if not lhs:
            continue
        features = lhs[conv.group(5).index("f")]
        gflop = 2.0 * np.prod(out_shape) * np.prod(window) * features / 1e9
        role = "kernel gradient" if np.prod(window) > 49 else "forward / input gradient"
        spatial = "x".join(map(str, window if role == "kernel gradient" else out_shape[1:3]))
        out[m.group(1)] = (f"conv, {role}, at {spatial}", gflop)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=2, help="traced steps (after 2 untraced)")
    ap.add_argument("--tap", action="store_true", help="per-tap kernel gradients everywhere")
    ap.add_argument("--top", type=int, default=12, help="groups to list")
    args = ap.parse_args()
    layers.TAP_GRAD_DEFAULT = args.tap
    from drn import train_step_setup

    step, (state, batch) = train_step_setup("surrogate", (240, 320), 5, batch_size=2)
    compiled = step.lower(state, batch).compile()
    for _ in range(2):
        jax.block_until_ready(compiled(state, batch))
    walls = []
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp, create_perfetto_trace=True)
        for _ in range(args.steps):
            t = time.perf_counter()
            jax.block_until_ready(compiled(state, batch))
            walls.append(time.perf_counter() - t)
        jax.profiler.stop_trace()
        trace = sorted(glob.glob(f"{tmp}/**/*.trace.json.gz", recursive=True))[-1]
        events = json.load(gzip.open(trace))["traceEvents"]
    convs = conv_groups(compiled.as_text())
    threads = {(e.get("pid"), e.get("tid")): e["args"].get("name", "") for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    group_ms, group_gflop, busy = collections.Counter(), collections.Counter(), collections.Counter()
    counted = collections.Counter()
    for e in events:
        if e.get("ph") != "X" or "dur" not in e or e["name"].startswith(RUNTIME):
            continue
        ms = e["dur"] / 1e3 / args.steps
        name = e["name"]
        label, gflop = convs.get(name, (f"other: {name.split('.')[0]}", 0.0))
        group_ms[label] += ms
        counted[name] += 1
        if counted[name] <= args.steps:  # FLOPs once per step
            group_gflop[label] += gflop / args.steps
        busy[threads.get((e.get("pid"), e.get("tid")), str(e.get("tid")))] += ms
    total = sum(group_ms.values())
    print(f"DRN train step (K = 5, batch 2, 240x320), per-tap kernel gradients: {args.tap}; "
          f"wall {np.median(walls):.2f} s (median of {args.steps}), op time {total / 1e3:.2f} s")
    print("thread busy (s): " + ", ".join(f"{v / 1e3:.2f}" for _, v in busy.most_common() if v > 50))
    roles = collections.Counter()
    for label, ms in group_ms.items():
        roles[label.split(", at")[0] if label.startswith("conv") else "other ops"] += ms
    print("by role (s): " + ", ".join(f"{k} {v / 1e3:.2f}" for k, v in roles.most_common()))
    conv_gflop = sum(group_gflop.values())
    a = jax.numpy.ones((2048, 2048), jax.numpy.float32)
    matmul = jax.jit(lambda x: x @ x).lower(a).compile()
    jax.block_until_ready(matmul(a))
    t = time.perf_counter()
    for _ in range(5):
        jax.block_until_ready(matmul(a))
    peak = 5 * 2 * 2048 ** 3 / (time.perf_counter() - t) / 1e9
    print(f"convolutions: {conv_gflop:.0f} GFLOP per step, {conv_gflop / np.median(walls):.0f} GFLOP/s of "
          f"wall time; a 2048^3 float32 matrix product runs at {peak:.0f} GFLOP/s here")
    print("\n| group | op time (ms) | share | GFLOP | GFLOP/s |\n|---|---|---|---|---|")
    for label, ms in group_ms.most_common(args.top):
        g = group_gflop[label]
        rate = f"{g / (ms / 1e3):.0f}" if g else "-"
        print(f"| {label} | {ms:.0f} | {100 * ms / total:.1f} % | {g:.1f} | {rate} |")


if __name__ == "__main__":
    main()
