"""How little baseline DIS flow can triangulate from: single-view triangulations of the shared
sequences binned by baseline / scene depth (the median GT depth), scored against GT.

    python experiments/parallax_floor.py --json docs/results/parallax_floor.json

Per keyframe and view (frames 1-32 away), the scale-free DIS triangulation's abs_rel on the pixels
it covers, its coverage and its median depth / GT depth. `jaxmvd.pipeline.views.MIN_PARALLAX_RATIO`
(the floor below which predict and adapt leave a view out) was chosen from this table.
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np

BINS = (0.0, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 1.0)
SEQUENCES = ("7scenes_redkitchen", "scannet_scene0707_00", "embedded")
SIZE = (240, 320)


def pairs_of(n: int):
    """(keyframe, view) pairs: every 3rd keyframe with its next two frames (the small ratios),
    and a sparser set with views up to 32 frames away (the large ones)."""
    dense = [(ref, ref + off) for ref in range(5, n - 5, 3) for off in (1, 2)]
    sparse = [(ref, ref + off) for ref in range(20, n - 40, max(1, n // 12))
              for off in (3, 4, 6, 8, 12, 16, 24, 32) if ref + off < n]
    return dense + sparse


def measure(names=SEQUENCES) -> list[dict]:
    from jaxmvd.data.catalog import open_named
    from jaxmvd.data.sample import build_sample
    from jaxmvd.pipeline.flow import compute_flows
    from jaxmvd.pipeline.keyframe import triangulate_sample

    rows = []
    for name in names:
        try:
            seq, _ = open_named(name)
        except FileNotFoundError as err:
            print(f"skipped {name}: {err}")
            continue
        for ref, view in pairs_of(len(seq)):
            sample = build_sample(seq, ref, [view], SIZE)
            gt = sample["gt_depth"]
            has_gt = gt > 0
            if has_gt.mean() < 0.2:
                continue
            flows, valid = compute_flows(sample, "dis")
            depth = np.asarray(triangulate_sample(sample, flows, valid, scale_free=True).depth)
            both = has_gt & (depth > 0)
            centres = sample["cam_to_world"][:, :3, 3]
            row = {"sequence": name, "keyframe": ref, "view": view,
                   "ratio": float(np.linalg.norm(centres[1] - centres[0]) / np.median(gt[has_gt])),
                   "coverage": float(both.sum() / has_gt.sum())}
            if both.sum() >= 100:
                row["abs_rel"] = float(np.mean(np.abs(depth[both] - gt[both]) / gt[both]))
                row["depth_over_gt"] = float(np.median(depth[both] / gt[both]))
            rows.append(row)
    return rows


def binned(rows: list[dict]) -> list[dict]:
    out = []
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        inside = [r for r in rows if lo <= r["ratio"] < hi]
        if not inside:
            continue
        scored = [r for r in inside if "abs_rel" in r]
        out.append({"ratio": [lo, hi], "pairs": len(inside),
                    "abs_rel_median": float(np.median([r["abs_rel"] for r in scored])) if scored else None,
                    "depth_over_gt_median": (float(np.median([r["depth_over_gt"] for r in scored]))
                                             if scored else None),
                    "coverage_mean": float(np.mean([r["coverage"] for r in inside]))})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=Path, help="write the rows and the table here")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", category=UserWarning)
    rows = measure()
    table = binned(rows)
    print("baseline / depth   pairs  abs_rel  depth/GT  coverage")
    for b in table:
        fmt = lambda x: "  -  " if x is None else f"{x:.3f}"  # noqa: E731
        print(f"{b['ratio'][0]:.4f}-{b['ratio'][1]:.4f}  {b['pairs']:5d}   {fmt(b['abs_rel_median'])}    "
              f"{fmt(b['depth_over_gt_median'])}    {b['coverage_mean']:.2f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"size": list(SIZE), "table": table, "rows": rows}, indent=1) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
