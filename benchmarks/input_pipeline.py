"""The prepared cache and its grain input pipeline: prepare cost, loader throughput, memory.

    python benchmarks/input_pipeline.py [--out docs/results/input_pipeline.json]
    python benchmarks/input_pipeline.py --raft --only-prepare --scenes 4 --size 240 320

On procedural datasets (`jaxmvd synth`, 64x96, 12 frames a scene) of 10 and 100 scenes:
- prepare: seconds and cache bytes per keyframe (DIS and GT flow; with --raft also RAFT-small,
  randomly initialised, 12 iterations, on the smallest dataset: a trained RAFT costs the same);
- loader: examples per second of `GrainBatches` (batch 4) with 0 and 2 worker processes,
  against the DRN's training step on the same batches (tiny width, as in the smoke config);
- memory: peak RSS of a whole 200-step training run (`train.py --config smoke`) on each dataset,
  which must not grow with the number of scenes (the examples are never all in memory).
`--size H W --only-prepare` times prepare at another size (e.g. the paper's 240x320).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _settings(train: str, flow: str = "dis", size: tuple[int, int] = (64, 96)):
    from experiments.configs import smoke
    from jaxmvd.train.settings import settings_from_dict

    c = smoke.get_config().to_dict()
    c["data"].update(train=train, eval="", flow=flow, size=tuple(size))
    return settings_from_dict(c)


def _random_raft():
    """RAFT-small with random weights (none can be downloaded here), as prepare's flow."""
    import jax
    import jax.numpy as jnp

    from jaxmvd.models import RAFT, init_variables
    from jaxmvd.pipeline import RaftFlow

    model = RAFT("small")
    z = jnp.zeros((1, 64, 96, 3))
    return RaftFlow(model, init_variables(model, jax.random.key(0), z, z, iters=1), iters=12)


def _prepare_entry(summary) -> dict:
    return {"scenes": summary.scenes, "keyframes": summary.keyframes,
            "s_per_keyframe": summary.seconds / summary.keyframes,
            "bytes_per_keyframe": summary.bytes / summary.keyframes}


def _peak_rss_mib(cmd: list[str]) -> tuple[float, float]:
    """(peak RSS in MiB, seconds) of a command run in a fresh child of a fresh Python."""
    wrapper = ("import resource, subprocess, sys, time; t = time.perf_counter(); "
               "r = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
               "assert r.returncode == 0, r.stderr[-2000:]; "
               "rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024; "
               "print(rss, time.perf_counter() - t)")
    out = subprocess.run([sys.executable, "-c", wrapper, *cmd], capture_output=True, text=True, cwd=ROOT,
                         check=True).stdout.split()
    return float(out[0]), float(out[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "input_pipeline.json")
    parser.add_argument("--scenes", type=int, nargs="+", default=[10, 100])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--raft", action="store_true", help="also time prepare with RAFT-small flow")
    parser.add_argument("--only-prepare", action="store_true", help="skip the loader and memory runs")
    parser.add_argument("--size", type=int, nargs=2, default=[64, 96], metavar=("H", "W"),
                        help="the synthetic scenes' and keyframes' size (the loader and memory runs: 64x96)")
    args = parser.parse_args()

    from jaxmvd.data.synthetic import write_dataset
    from jaxmvd.train.input_pipeline import GrainBatches
    from jaxmvd.train.prepare import PreparedCache, prepare

    work = Path(tempfile.mkdtemp(prefix="jaxmvd_input_pipeline_"))
    results: dict = {"prepare": {}, "loader": {}, "training_rss": {}}
    suffix = "" if tuple(args.size) == (64, 96) else f"_{args.size[0]}x{args.size[1]}"
    if suffix and not args.only_prepare:
        parser.error("--size other than 64 96 times prepare only: add --only-prepare")
    for n in args.scenes:
        root = work / f"synth{n}"
        write_dataset(root, n, 12, tuple(args.size), seed=0, progress=False)
        for flow in ("dis", "gt"):
            s = _settings(f"dataset:{root}", flow, args.size)
            summary = prepare(s.data.train, s.data, work / f"cache{n}_{flow}", progress=False)
            results["prepare"][f"{n}_{flow}{suffix}"] = _prepare_entry(summary)
            print(f"prepare {n} scenes at {args.size[0]}x{args.size[1]}, {flow}: {summary}", flush=True)
    if args.raft:
        n = min(args.scenes)
        s = _settings(f"dataset:{work / f'synth{n}'}", "raft", args.size)
        summary = prepare(s.data.train, s.data, work / f"cache{n}_raft", raft=_random_raft(), progress=False)
        results["prepare"][f"{n}_raft{suffix}"] = {
            **_prepare_entry(summary), "raft": "small, random init, 12 iterations (compile included)"}
        print(f"prepare {n} scenes at {args.size[0]}x{args.size[1]}, raft: {summary}", flush=True)
    if args.only_prepare:
        previous = json.loads(args.out.read_text()) if args.out.is_file() else {}
        args.out.write_text(json.dumps({**previous, "prepare": {**previous.get("prepare", {}),
                                                                  **results["prepare"]}}, indent=2) + "\n")
        print(f"wrote {args.out} (prepare entries)")
        return

    largest = max(args.scenes)
    cache = PreparedCache(next((work / f"cache{largest}_dis").iterdir()))
    for workers in (0, 2):
        loader = GrainBatches(cache, 4, 400, 0, True, None, None, process_index=0, process_count=1,
                              workers=workers)
        for step in range(20):  # warm-up (worker start)
            loader(step)
        t = time.perf_counter()
        for step in range(20, 220):
            loader(step)
        seconds = time.perf_counter() - t
        results["loader"][f"workers_{workers}"] = {"examples_per_s": 200 * 4 / seconds,
                                                   "batch_s": seconds / 200}
        print(f"loader, {workers} workers: {200 * 4 / seconds:.0f} examples/s "
              f"({1000 * seconds / 200:.1f} ms a batch of 4)", flush=True)

    for n in args.scenes:
        workdir = work / f"run{n}"
        cmd = [sys.executable, str(ROOT / "experiments" / "train.py"), "--config", "smoke", "--workdir",
               str(workdir), f"--config.data.train=dataset:{work / f'synth{n}'}", "--config.data.eval=",
               f"--config.optim.steps={args.steps}", f"--config.loop.checkpoint_every={args.steps}",
               "--config.loop.progress=False", "--config.loop.num_devices=1",
               f"--config.data.prepared={work / f'cache{n}_dis'}"]
        rss, seconds = _peak_rss_mib(cmd)
        records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
        step_s = statistics.median(r["step_time_s"] for r in records[5:])
        results["training_rss"][str(n)] = {"peak_rss_mib": rss, "seconds": seconds, "median_step_s": step_s}
        print(f"training {args.steps} steps on {n} scenes: peak RSS {rss:.0f} MiB, median step "
              f"{1000 * step_s:.1f} ms (loader included), {seconds:.0f} s", flush=True)

    rss = [v["peak_rss_mib"] for v in results["training_rss"].values()]
    results["rss_spread"] = (max(rss) - min(rss)) / min(rss)
    loader_s = results["loader"]["workers_0"]["batch_s"]
    step_s = min(v["median_step_s"] for v in results["training_rss"].values())
    results["loader_share_of_smoke_step"] = loader_s / step_s
    print(f"peak RSS spread {100 * results['rss_spread']:.1f} %; the loader's batch is "
          f"{100 * loader_s / step_s:.0f} % of the tiny DRN's whole step (workers 0)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
