"""Views chosen from the poses against fixed offsets: the triangulation's RMSE (DIS flow, the
scale-free gate) of every fixed offset set of a sweep and of the `baseline` policy.

    python experiments/views_study.py --out docs/results/views.json

Sequences: the embedded HoloLens sample, 7-Scenes RedKitchen at every file and at every 4th
(a camera 4x faster), and a dense procedural trajectory (5 mm between frames at about 2.7 m, a
30 Hz hand-held camera's spacing). Each on 9-10 keyframes spread over it; GT depth only scores.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SWEEP = ((-1, 1), (-2, -1, 1, 2), (-4, -2, 2, 4), (-6, -3, 3, 6), (-8, -4, 4, 8), (-10, -5, 5, 10),
         (-16, -8, 8, 16), (-20, -10, 10, 20), (-30, -15, 15, 30), (-40, -20, 20, 40))
RATIOS = (0.01, 0.015, 0.02, 0.03)
SIZE = (240, 320)


def triangulated(seq, ref: int, views):
    """(sample, triangulation) of keyframe `ref` from `views`: DIS flow, the scale-free gate."""
    from jaxmvd.data import build_sample
    from jaxmvd.pipeline import compute_flows, triangulate_sample

    sample = build_sample(seq, ref, views, SIZE)
    flows, valid = compute_flows(sample, "dis")
    return sample, triangulate_sample(sample, flows, valid, scale_free=True)


def rmse_on_gt(depth, gt) -> float:
    """RMSE of `depth` on the pixels with GT and a depth (NaN where there are none)."""
    from jaxmvd.metrics import depth_metrics

    scored = (gt > 0) & (depth > 0)
    return depth_metrics(depth, gt, scored)["rmse"] if scored.any() else np.nan


def triangulation_rmse(seq, refs, views_of) -> float:
    """Mean over keyframes of the triangulation's RMSE on pixels with GT and a triangulated depth."""
    out = []
    for ref in refs:
        sample, tri = triangulated(seq, ref, views_of(ref))
        out.append(rmse_on_gt(np.asarray(tri.depth), sample["gt_depth"]))
    return float(np.nanmean(out))


def every_nth(seq, n: int):
    """Every n-th frame of a Sequence, as a Sequence (a camera n times faster)."""
    from jaxmvd.data.sequence import Sequence

    idx = list(range(0, len(seq), n))
    depth_k = seq.depth_intrinsics
    depth_k = depth_k if depth_k is None or isinstance(depth_k, str) else depth_k[idx]
    return Sequence(seq.root, seq.format, [seq.names[i] for i in idx], [seq.image_paths[i] for i in idx],
                    seq.cam_to_world[idx], seq.intrinsics[idx], [seq.depth_paths[i] for i in idx],
                    seq.depth_scale, depth_k, seq.depth_invalid)


def study(name, seq, refs) -> dict:
    from jaxmvd.geometry import select_frames
    from jaxmvd.pipeline.views import choose_ratio, scene_depth

    t = time.perf_counter()
    depth = scene_depth(seq, SIZE)
    fixed = {}
    for offsets in SWEEP:
        if all(0 <= r + o < len(seq) or 0 <= r - o < len(seq) for r in refs for o in offsets):
            fixed[str(offsets)] = triangulation_rmse(
                seq, refs, lambda r, o=offsets: select_frames(seq.cam_to_world, r, "fixed", o))
    def baseline(ratio):
        return lambda r: select_frames(seq.cam_to_world, r, "baseline", scene_depth=depth, ratio=ratio)

    policy = {str(ratio): triangulation_rmse(seq, refs, baseline(ratio)) for ratio in RATIOS}
    t_auto = time.perf_counter()
    auto, shares = choose_ratio(seq, depth, SIZE)  # --baseline-ratio auto (the commands' default)
    t_auto = time.perf_counter() - t_auto
    policy["auto"] = triangulation_rmse(seq, refs, baseline(auto))
    best = min(fixed, key=fixed.get)
    out = {"keyframes": refs, "scene_depth": depth, "fixed": fixed, "baseline": policy, "best_fixed": best,
           "baseline_over_best": {r: v / fixed[best] for r, v in policy.items()},
           "auto": {"ratio": auto, "usable_share": {str(r): v for r, v in shares.items()},
                    "seconds": t_auto},
           "seconds": time.perf_counter() - t}
    print(name, json.dumps(out), flush=True)
    return out


def study_cases() -> dict:
    """{(title, short name): (sequence, keyframes)} of the study's four sequences."""
    from jaxmvd.data import SyntheticSequence
    from jaxmvd.data.catalog import open_named

    holo, _ = open_named("embedded")
    kitchen, _ = open_named("7scenes_redkitchen")
    kitchen4 = every_nth(kitchen, 4)
    dense = SyntheticSequence(num_frames=160, size=SIZE, seed=3, step=0.005)

    def spread(n, margin, k=9):
        return sorted({int(x) for x in np.linspace(margin, n - 1 - margin, k)})

    return {("hololens (embedded)", "hololens"): (holo, list(range(35, 170, 15))),
            ("redkitchen", "redkitchen"): (kitchen, spread(len(kitchen), 40)),
            ("redkitchen, every 4th file", "redkitchen_every4"): (kitchen4, spread(len(kitchen4), 32)),
            ("procedural, 5 mm a frame", "synthetic_dense"): (dense, list(range(40, 121, 10)))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/views_study.json"))
    args = p.parse_args(argv)
    results = {title: study(name, seq, refs) for (title, name), (seq, refs) in study_cases().items()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
