"""Post-hoc gates between the triangulated and the refined depth of a trained run
(`python experiments/gate_study.py`): which pixels should keep the triangulation?

Each gate keeps the triangulated depth where a test passes and the refined depth elsewhere (or,
for "fuse", averages them), scored on a run's calibration frames, its own held-out frames and a
transfer target, over a grid of thresholds:

- sigma: |refined - triangulated| <= k sigma (the refinement's change is within its own sigma);
- residual: residual <= k depth (the triangulation's residual, relative);
- tri_rel: residual / (sqrt_hessian depth) <= k (the triangulation's own first-order relative
  depth error; what `jaxmvd.pipeline.keep_triangulation` does);
- tri_vs_sigma: residual / sqrt_hessian <= k sigma (the triangulation more certain than the DRN);
- fuse: inverse-variance average of the two, the triangulation's sigma residual / sqrt_hessian
  scaled by k (no hard gate).
"""

from __future__ import annotations

import copy

import numpy as np

from jaxmvd.data.dataset import parse_sources
from jaxmvd.evaluation.refined import evaluate_ranges
from jaxmvd.metrics import depth_metrics
from jaxmvd.pipeline import keep_triangulation
from jaxmvd.studies.transfer import transfer_section
from jaxmvd.train.settings import settings_from_dict

GRIDS = {"sigma": (0.5, 1.0, 1.5, 2.0, 3.0), "residual": (0.005, 0.01, 0.02, 0.05),
         "tri_rel": (0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0), "tri_vs_sigma": (0.1, 0.25, 0.5, 1.0, 2.0),
         "fuse": (0.5, 1.0, 2.0, 4.0, 8.0)}
ARRAYS = ("gt_depth", "tri_depth", "residual", "sqrt_hessian", "sigma", "refined")
SCORED = ("rmse", "abs_rel", "delta_1.05", "delta_1.25")


def gate_depth(a: dict, kind: str, k: float) -> tuple[np.ndarray, float]:
    """(depth, share of the triangulated pixels that keep the triangulation, or its mean weight
    for "fuse") of gate `kind` at threshold k, on arrays `a` (ARRAYS, [N, H, W])."""
    tri, ref, sigma = a["tri_depth"], a["refined"], a["sigma"]
    res, sqrt_h = a["residual"], a["sqrt_hessian"]
    has = tri > 0
    # Guard: no parallax (sqrt_h 0) gives no error estimate: an infinite one, never kept.
    tri_sigma = np.where(sqrt_h > 0, res / np.where(sqrt_h > 0, sqrt_h, 1.0), np.inf)
    if kind == "fuse":
        w_tri = 1.0 / np.maximum(k * tri_sigma, 1e-6) ** 2
        w_ref = 1.0 / np.maximum(sigma, 1e-6) ** 2
        w = np.where(has, w_tri / (w_tri + w_ref), 0.0)
        return w * tri + (1 - w) * ref, float(w[has].mean())
    if kind == "tri_rel":  # the pipeline's own gate
        gated = {"tri_depth": tri, "residual": res, "sqrt_hessian": sqrt_h, "depth": ref[None]}
        out = keep_triangulation(gated, k)
        return out["depth"][-1], float(out["kept_triangulation"][has].mean())
    keep = {"sigma": lambda: np.abs(ref - tri) <= k * sigma, "residual": lambda: res <= k * tri,
            "tri_vs_sigma": lambda: tri_sigma <= k * sigma}[kind]()
    keep &= has
    return np.where(keep, tri, ref), float(keep[has].mean())


def collect(member, d, splits: dict) -> dict[str, dict]:
    """{split: ARRAYS concatenated over its ranges} of a loaded `Member` as it runs (load it with
    keep_triangulation=0 and triangulation_sigma 0 for the network's own outputs, as the studies
    do), with its sigma times the member's scale, on the frame ranges of each split
    (DataSettings `d` says how)."""
    out = {}
    refine = member.refiner(calibrated=False)
    for split, ranges in splits.items():
        _, results = evaluate_ranges(refine, ranges, size=d.size, policy=d.policy, offsets=d.offsets,
                                     num_views=d.num_views, flow=d.flow, baseline=member.meta["baseline"],
                                     raft=member.raft, sigma_relative=member.sigma_relative, progress=False,
                                     sigma_scale=member.sigma_scale)
        arrays = {x: np.concatenate([getattr(r, x) for r in results]) for x in ARRAYS if x != "refined"}
        arrays["refined"] = np.concatenate([r.depth[:, -1] for r in results])
        out[split] = arrays
    return out


def collect_run(member, config: dict) -> dict[str, dict]:
    """`collect` on a transfer config's (a dict) calibration frames ("calibrate"), held-out frames
    ("own") and `transfer.targets` ("target")."""
    config = copy.deepcopy(config)
    targets = parse_sources(transfer_section(config)["targets"])
    d = settings_from_dict(config).data
    return collect(member, d, {"calibrate": d.calibrate, "own": d.eval, "target": targets})


def _scores(a: dict, depth: np.ndarray) -> dict[str, float]:
    per = [depth_metrics(p, g, (g > 0) & (t > 0)) for p, g, t in zip(depth, a["gt_depth"], a["tri_depth"])]
    return {m: float(np.mean([x[m] for x in per])) for m in SCORED}


def study(collected: dict[str, dict], grids: dict = GRIDS) -> dict:
    """{split: {"triangulated", "refined", "KIND:K": scores (+ "kept")}} over every gate and k."""
    report = {}
    for split, a in collected.items():
        rows = {"triangulated": _scores(a, a["tri_depth"]), "refined": _scores(a, a["refined"])}
        for kind, values in grids.items():
            for k in values:
                depth, kept = gate_depth(a, kind, k)
                rows[f"{kind}:{k}"] = {**_scores(a, depth), "kept": kept}
        report[split] = rows
    return report


def format_report(report: dict) -> str:
    """Markdown: every split's rows relative to its triangulation."""
    lines = ["| split | depth | RMSE | abs_rel | δ<1.05 | δ<1.25 | kept |", "|---" * 7 + "|"]
    for split, rows in report.items():
        t = rows["triangulated"]
        for name, m in rows.items():
            kept = f"{100 * m['kept']:.0f} %" if "kept" in m else "-"
            lines.append(f"| {split} | {name} | {m['rmse'] / t['rmse']:.3f}x "
                         f"| {m['abs_rel'] / t['abs_rel']:.3f}x | {m['delta_1.05'] - t['delta_1.05']:+.1f} "
                         f"| {m['delta_1.25'] - t['delta_1.25']:+.1f} | {kept} |")
    return "\n".join(lines)
