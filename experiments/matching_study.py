"""Front ends that use the known poses against DIS flow: the triangulation each gives on the
held-out SUN3D pairs (DPSNet's protocol) and on the sequences, end-point error by baseline, cost.

    python experiments/matching_study.py --json docs/results/matching.json [--sweepnet-steps 1500]

Front ends (`jaxmvd.studies.matching`): dis, dis_rot, dis_fine, sgm, sweepnet (trained here on the
60 SUN3D training pairs of experiments/splits/sun3d_train.txt, both views as targets; never on a
held-out pair). SGM's penalties were chosen on 10 of the training pairs. Every number on SUN3D is
on the 20 held-out pairs (experiments/splits/sun3d_heldout.txt, 40 samples) at 240x320.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np

SIZE = (240, 320)
BINS = (0.0, 0.05, 0.1, 0.2, 10.0)  # baseline / median GT depth of the pair
SEQUENCES = {"embedded": ("150:200:5", (-2, -1, 1, 2)), "hololens_dvmvs": ("150:200:5", (-2, -1, 1, 2)),
             "7scenes_redkitchen": ("400:500:5", (-6, -3, 3, 6))}
SPLITS = Path(__file__).resolve().parent / "splits"
SGM_PENALTIES = ((0.05, 0.5), (0.1, 1.0), (0.2, 2.0), (0.1, 3.0))  # (P1, P2) per census bit


def pair_samples(root: Path, listing: str):
    from jaxmvd.data import build_sample, open_sequence
    from jaxmvd.data.dataset import list_scenes

    out = []
    for folder in list_scenes(root, str(SPLITS / listing)):
        seq = open_sequence(folder)
        for k in range(2):
            out.append((seq, k, build_sample(seq, k, [1 - k], SIZE)))
    return out


def score_pairs(source, samples) -> dict:
    """DPSNet's protocol on the triangulation of `source`, EPE by baseline bin, the residual's
    AUSE, seconds per view."""
    from jaxmvd.evaluation.benchmark import dpsnet_mask, pool, resize_to, score_sample
    from jaxmvd.metrics import sparsification
    from jaxmvd.pipeline.flow import gt_flows
    from jaxmvd.pipeline.keyframe import triangulate_sample

    scored, seconds, tri_all, gt_all, test_all = [], [], [], [], []
    epe = {i: [] for i in range(len(BINS) - 1)}
    for seq, k, sample in samples:
        t = time.perf_counter()
        flows, valid = source(sample, None)
        seconds.append(time.perf_counter() - t)
        tri = triangulate_sample(sample, flows, valid, scale_free=True)
        depth, res, sh = (np.asarray(x) for x in tri)
        gt_full = seq[k].depth
        scored.append(score_sample(gt_full, {"triangulated": resize_to(depth, gt_full.shape, holes=True)}))
        gt = sample["gt_depth"]
        reference, ok = (np.asarray(x) for x in gt_flows(gt, sample["K"], sample["rel_poses"]))
        centres = sample["cam_to_world"][:, :3, 3]
        ratio = np.linalg.norm(centres[1] - centres[0]) / np.median(gt[gt > 0])
        b = int(np.searchsorted(BINS, ratio, side="right") - 1)
        both = ok[0] & valid[0] & (gt > 0)
        if both.any():
            epe[b].append(float(np.median(np.linalg.norm(flows[0] - reference[0], axis=-1)[both])))
        m = dpsnet_mask(gt) & (depth > 0) & (sh > 0)
        tri_all.append(depth[m])
        gt_all.append(gt[m])
        test_all.append((res / (sh * np.where(depth > 0, depth, 1.0)))[m])
    pooled = pool(scored, rows=("triangulated",))["triangulated"]
    sp = sparsification(np.concatenate(tri_all), np.concatenate(gt_all), np.concatenate(test_all))
    return {**{k: pooled[k] for k in ("abs_rel", "rmse", "delta_1.25", "coverage", "n", "no_pixels")},
            "epe_median_by_baseline": {f"{BINS[i]}-{BINS[i + 1]}": (float(np.median(v)) if v else None)
                                       for i, v in epe.items()},
            "pairs_by_baseline": {f"{BINS[i]}-{BINS[i + 1]}": len(v) for i, v in epe.items()},
            "residual_ause": float(sp["ause"]), "seconds_per_view": float(np.median(seconds))}


def score_sequence(source, name) -> dict:
    from jaxmvd.data.catalog import open_named
    from jaxmvd.data.keyframes import parse_keyframes
    from jaxmvd.data.sample import build_sample
    from jaxmvd.geometry import select_frames
    from jaxmvd.metrics import depth_metrics
    from jaxmvd.pipeline.keyframe import triangulate_sample

    seq, _ = open_named(name)
    keyframes, offsets = SEQUENCES[name]
    rows, seconds = [], []
    for k in parse_keyframes(keyframes, len(seq)):
        sample = build_sample(seq, k, select_frames(seq.cam_to_world, k, "fixed", offsets, 4), SIZE)
        t = time.perf_counter()
        flows, valid = source(sample, None)
        seconds.append(time.perf_counter() - t)
        depth = np.asarray(triangulate_sample(sample, flows, valid, scale_free=True).depth)
        gt = sample["gt_depth"]
        both = (gt > 0) & (depth > 0)
        rows.append({**depth_metrics(depth, gt, both), "coverage": 100 * both.sum() / max((gt > 0).sum(), 1)})
    return {"rmse": float(np.mean([r["rmse"] for r in rows])),
            "abs_rel": float(np.mean([r["abs_rel"] for r in rows])),
            "coverage": float(np.mean([r["coverage"] for r in rows])), "keyframes": len(rows),
            "seconds_per_keyframe": float(np.median(seconds))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data"
                        / "demon_sun3d", help="the SUN3D split in DPSNet's layout")
    parser.add_argument("--front-ends", nargs="*", default=["dis", "dis_rot", "dis_fine", "sgm", "sweepnet"])
    parser.add_argument("--sweepnet-steps", type=int, default=1500)
    parser.add_argument("--sequences", nargs="*", default=list(SEQUENCES))
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    warnings.filterwarnings("ignore", category=UserWarning)
    from jaxmvd.pipeline.flow import FLOW_SOURCES
    from jaxmvd.studies import matching

    sources = {"dis": FLOW_SOURCES["dis"], "dis_rot": FLOW_SOURCES["dis_rot"],
               "dis_fine": matching.dis_fine_source, "sgm": matching.sgm_source}
    held = pair_samples(args.root, "sun3d_heldout.txt")
    results = {"size": list(SIZE), "heldout_samples": len(held), "front_ends": {}}
    if "sgm" in args.front_ends:  # SGM's penalties: chosen on 10 training pairs
        tuning = pair_samples(args.root, "sun3d_train.txt")[:20]
        choice = {}
        for p1, p2 in SGM_PENALTIES:
            matching.SGM.update(p1=p1, p2=p2)
            choice[f"{p1},{p2}"] = score_pairs(matching.sgm_source, tuning)["abs_rel"]
        p1, p2 = (float(x) for x in min(choice, key=choice.get).split(","))
        matching.SGM.update(p1=p1, p2=p2)
        results["sgm_penalties"] = {"chosen": [p1, p2], "training_abs_rel": choice}
        print(f"SGM penalties on 10 training pairs (abs_rel): {choice}; chosen P1 {p1}, P2 {p2} per census "
              "bit")
    if "sweepnet" in args.front_ends:
        t = time.perf_counter()
        train = [matching.sweepnet_example(s) for _, _, s in pair_samples(args.root, "sun3d_train.txt")]
        params = matching.train_sweepnet(train, args.sweepnet_steps)
        results["sweepnet_training"] = {"steps": args.sweepnet_steps, "examples": len(train),
                                        "seconds": time.perf_counter() - t}
        sources["sweepnet"] = matching.sweepnet_source(params)
    for name in args.front_ends:
        row = {"sun3d_heldout": score_pairs(sources[name], held)}
        for seq in args.sequences:
            try:
                row[seq] = score_sequence(sources[name], seq)
            except FileNotFoundError as err:
                print(f"skipped {seq}: {err}")
        results["front_ends"][name] = row
        s = row["sun3d_heldout"]
        seqs = "; ".join(f"{q} RMSE {row[q]['rmse']:.3f} cov {row[q]['coverage']:.1f}" for q in args.sequences
                         if q in row)
        print(f"{name}: SUN3D held-out abs_rel {s['abs_rel']:.4f} coverage {s['coverage']:.1f} % residual "
              f"AUSE {s['residual_ause']:.3f}, {1e3 * s['seconds_per_view']:.0f} ms a view; {seqs}",
              flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
