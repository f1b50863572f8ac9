"""`jaxmvd adapt` cost: a 50-keyframe sequence at 240x320 on this machine.

    python benchmarks/adapt.py --checkpoint runs/default [--steps 300] [--workdir /tmp/adapt_bench]

The embedded sample's keyframes 2, 6, ..., 198 (50; views -2 -1 1 2) adapted from CHECKPOINT
with the default settings (batch 4 of 128x160 crops, the photometric loss): wall seconds of the
input preparation (DIS flow, triangulation, normals), of the whole fine-tuning (compile included)
and per step (the median after the first), and the process's peak RSS. The workdir is emptied
first.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxmvd.data import EMBEDDED_SAMPLE, open_sequence  # noqa: E402
from jaxmvd.geometry import select_frames  # noqa: E402
from jaxmvd.train.adapt import AdaptSettings, adapt_checkpoint  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, default=Path("runs/default"))
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--workdir", type=Path, default=Path("/tmp/adapt_bench"))
    args = p.parse_args()
    shutil.rmtree(args.workdir, ignore_errors=True)
    seq = open_sequence(EMBEDDED_SAMPLE)
    planned = {k: select_frames(seq.cam_to_world, k, "fixed", (-2, -1, 1, 2), 4) for k in range(2, 199, 4)}
    t = time.perf_counter()
    summary = adapt_checkpoint(seq, planned, args.checkpoint, args.workdir, AdaptSettings(steps=args.steps))
    wall = time.perf_counter() - t
    lines = (args.workdir / "metrics.jsonl").read_text().splitlines()
    steps = [json.loads(line)["step_time_s"] for line in lines]
    out = {"keyframes": len(planned), "steps": args.steps, "wall_s": wall,
           "prepare_s": summary["timings"]["prepare_s"], "train_s": summary["timings"]["train_s"],
           "first_step_s": steps[0], "step_s_median": statistics.median(steps[1:]),
           "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
