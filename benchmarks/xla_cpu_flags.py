"""Two XLA:CPU settings, on and off: DRN training-step time, and gradient accuracy.

    python benchmarks/xla_cpu_flags.py [--rounds 2] [--repeats 4] [--accuracy-only]

- YNNPACK: jaxlib 0.10 hands convolutions and matrix products to YNNPACK fusions;
  `--xla_cpu_experimental_ynn_fusion_type=` (empty) turns them off (Eigen's kernels instead).
- exact math: `--xla_cpu_enable_platform_dependent_math=false` turns off XLA's
  platform-dependent approximations of transcendental functions (the test suite runs with it;
  tests/conftest.py says why).
Each setting runs in its own process (XLA reads XLA_FLAGS once), alternated `--rounds` times:

1. speed: the reference DRN's training step (K = 5, batch 2, 240x320, Adam; as
   `benchmarks/drn.py`), median of `--repeats`, and XLA's planned temporaries;
2. accuracy: the gradient of the tiny DRN's loss (K = 2, batch 4, 64x64, the inputs of
   tests/test_train_core.py) in float32 with each setting, against the same gradient in float64.
   Per parameter leaf: max |g32 - g64| / max |g64| (leaves with max |g64| < 1e-5 left out: the
   conv biases that a BatchNorm follows have a zero gradient up to round-off), and the leaf
   on which tests/test_train_core.py's pmap check failed without exact math (resnet_depth bn1 bias).
docs/benchmarks.md ("Float32 accuracy", "The DRN training step") has the figures and why jaxmvd
keeps XLA's defaults.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
YNN_OFF = "--xla_cpu_experimental_ynn_fusion_type="
EXACT = "--xla_cpu_enable_platform_dependent_math=false"
SETTINGS = {"XLA default": "", "YNNPACK off": YNN_OFF, "exact math": EXACT,
            "YNNPACK off, exact math": f"{YNN_OFF} {EXACT}"}
SENSITIVE = "['resnet_depth']['bn1']['bias']"


def child_speed(repeats: int) -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import jax
    from drn import train_step_setup

    step, (state, batch) = train_step_setup("surrogate", (240, 320), 5, batch_size=2)
    compiled = step.lower(state, batch).compile()
    jax.block_until_ready(compiled(state, batch))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(state, batch))
        times.append(time.perf_counter() - t)
    print(statistics.median(times), compiled.memory_analysis().temp_size_in_bytes / 2 ** 20)


def child_grad(out: str, x64: bool) -> None:
    import jax

    if x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    sys.path.insert(0, str(ROOT / "tests"))
    from test_train_core import _drn_batch

    from jaxmvd.models import DRN
    from jaxmvd.train import drn_loss_fn

    dtype = jnp.float64 if x64 else jnp.float32
    model = DRN(irm="surrogate", iterations=2, config="tiny")
    batch = _drn_batch(size=(64, 64))
    names = ("image", "normals", "tri_depth", "confidence")
    variables = model.init(jax.random.key(0), *(batch[k][:1] for k in names))
    cast = lambda tree: jax.tree.map(lambda x: jnp.asarray(x, dtype), tree)  # noqa: E731
    variables, batch = cast(variables), cast(batch)
    loss_fn = drn_loss_fn(model)
    grads = jax.jit(jax.grad(lambda p: loss_fn(p, variables["batch_stats"], batch)[0]))(variables["params"])
    np.savez(out, **{jax.tree_util.keystr(p): np.asarray(g, np.float64)
                     for p, g in jax.tree_util.tree_leaves_with_path(grads)})


def run_child(args: list[str], flags: str) -> str:
    env = dict(os.environ)
    inherited = env.get("XLA_FLAGS", "").replace(YNN_OFF, "").replace(EXACT, "")
    env["XLA_FLAGS"] = f"{inherited} {flags}".strip()
    return subprocess.run([sys.executable, __file__, *args], env=env, check=True, capture_output=True,
                          text=True).stdout.strip()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--accuracy-only", action="store_true", help="skip the timing")
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        if args.child[0] == "speed":
            child_speed(args.repeats)
        else:
            child_grad(args.child[1], args.child[0] == "grad64")
        return
    if not args.accuracy_only:
        speed(args)
    accuracy()


def speed(args: argparse.Namespace) -> None:
    print("| setting | DRN train step s (K = 5, batch 2, 240x320), per round | peak temporaries MiB |")
    print("|---|---|---|")
    rows = {name: [] for name in SETTINGS}
    for _ in range(args.rounds):
        for name, flags in SETTINGS.items():
            line = run_child(["--child", "speed", "--repeats", str(args.repeats)], flags)
            rows[name].append(tuple(map(float, line.splitlines()[-1].split())))
    for name, runs in rows.items():
        print(f"| {name} | {' / '.join(f'{s:.2f}' for s, _ in runs)} | {runs[0][1]:.0f} |", flush=True)


def accuracy() -> None:
    import numpy as np

    with tempfile.TemporaryDirectory() as tmp:
        paths = {name: f"{tmp}/{i}.npz" for i, name in enumerate(SETTINGS)}
        for name, flags in SETTINGS.items():
            run_child(["--child", "grad", paths[name]], flags)
        run_child(["--child", "grad64", f"{tmp}/f64.npz"], "")
        ref = np.load(f"{tmp}/f64.npz")
        grads = {name: np.load(path) for name, path in paths.items()}
        errors = {name: {} for name in SETTINGS}
        for key in ref.files:
            scale = np.abs(ref[key]).max()
            if scale < 1e-5:
                continue
            for name in SETTINGS:
                errors[name][key] = float(np.abs(grads[name][key] - ref[key]).max() / scale)
    print("\nTiny DRN gradient (batch 4, 64x64) against float64: max |g32 - g64| / max |g64| per leaf\n")
    print(f"| setting | median over leaves | `{SENSITIVE}` | worst leaf | its error |")
    print("|---|---|---|---|---|")
    for name, errs in errors.items():
        worst = max(errs, key=errs.get)
        print(f"| {name} | {statistics.median(errs.values()):.1e} | {errs[SENSITIVE]:.1e} | `{worst}` "
              f"| {errs[worst]:.1e} |")


if __name__ == "__main__":
    main()
