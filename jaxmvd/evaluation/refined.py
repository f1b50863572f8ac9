"""Evaluate the whole pipeline on keyframes of any sequence: triangulated vs the classical
baseline vs refined depth, with the predicted uncertainty's sparsification.

Protocol (REFERENCE §6, as the triangulation table): metrics per image, then averaged over
keyframes; no median scaling; no depth cap. All three rows are scored on the same pixels: GT > 0
and a triangulated depth (the refined depth is dense; `refined_dense` scores it on every GT
pixel). Uncertainty: pixels pooled over keyframes, ranked by the predicted Laplace scale sigma
(metres); `rmse_kept[p]` is the RMSE of the p % least uncertain, `oracle_kept[p]` that of the p %
smallest true errors (the best any ranking can do), AUSE the area between their sparsification
curves; `ause_residual` ranks the refined errors by the triangulation residual instead.
Calibration: the share of pixels inside the central 50/80/90 % intervals of Laplace(0, sigma),
the NLL, and the reliability curve, of sigma after the checkpoint's post-hoc scale (`sigma_scale`,
fitted on held-out frames of the training sources by `fit_calibration`; 1 = raw); "raw" holds
the same of the unscaled sigma. The scale never changes a ranking (AUSE, kept RMSE).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jaxmvd.data.catalog import open_named
from jaxmvd.data.keyframes import FrameRange, select_keyframes
from jaxmvd.geometry import select_frames
from jaxmvd.geometry.frames import BASELINE_RATIO
from jaxmvd.metrics import (
    COVERAGE_LEVELS,
    depth_metrics,
    fit_sigma_scale,
    kept_rmse,
    laplace_coverage,
    laplace_nll,
    reliability,
    sparsification,
)
from jaxmvd.pipeline import classical_baseline, triangulate_sample
from jaxmvd.pipeline.keyframe import keyframe_samples, sigma_metres

KEPT = (100, 95, 90, 80, 70)
PROTOCOL = (
    "Protocol (REFERENCE §6): {h}x{w}; metrics per image over pixels with GT > 0 and a triangulated "
    "depth (the same pixels for every row), averaged over keyframes; no median scaling, no depth cap; "
    "refined depth clipped to the triangulation's range ((0.1, 10) m; for a scale-free DRN (0.05, 5) "
    "times the keyframe's scale). "
    "Coverage = % of GT-valid pixels scored. Baseline = confidence-weighted median filter of the "
    "triangulation (window {window}, {weighting} weights, chosen on training frames). Uncertainty: "
    "pixels pooled; RMSE of the least-uncertain share kept; oracle = ranking by the true error."
)


@dataclass
class KeyframeResults:
    """Arrays [N, H, W] of one sequence's evaluated keyframes (depth and log_scale [N, K+1, H, W])."""

    name: str
    keyframes: list[int]
    views: list[list[int]]
    image: np.ndarray
    gt_depth: np.ndarray
    tri_depth: np.ndarray
    residual: np.ndarray
    sqrt_hessian: np.ndarray
    baseline: np.ndarray
    normals: np.ndarray | None = None
    depth: np.ndarray | None = None  # refined, every IRM step
    sigma: np.ndarray | None = None  # predicted Laplace scale of the last step, metres (scaled)
    extra: dict = field(default_factory=dict)
    sigma_scale: float = 1.0  # the post-hoc factor already applied to sigma


def run_keyframes(sequence: str, frames: FrameRange | None, *, size, policy: str, offsets, num_views: int,
                  flow: str, baseline: dict, refiner=None, raft=None, sigma_relative: bool = False,
                  keyframes=None, format: str = "auto", calibration: dict | None = None,  # noqa: A002
                  progress: bool = True, opened: tuple | None = None,
                  sigma_scale: float = 1.0, scale_free: bool = False,
                  flow_cache: dict | None = None, scene_depth: float | None = None,
                  baseline_ratio: float = BASELINE_RATIO) -> KeyframeResults:
    """Triangulate (and refine, with `refiner` from `jaxmvd.pipeline.make_refiner`) the
    keyframes of a sequence: every keyframe of a frame range (views from the same range), or the
    listed `keyframes` (views from the whole sequence). `baseline` = {"window", "weighting"};
    `calibration`: open_sequence overrides (intrinsics, depth_intrinsics, ...); `opened`: the
    (Sequence, default offsets) that `open_named` already returned for them, not opened again;
    `sigma_scale`: the checkpoint's post-hoc factor for sigma (`fit_calibration`); `scale_free`:
    without a refiner, triangulate with the scale-free depth gate (a refiner has its own);
    `flow_cache`: see `jaxmvd.pipeline.keyframe.keyframe_samples`; `scene_depth`, `baseline_ratio`:
    the `baseline` policy's (`jaxmvd.pipeline.views.scene_depth`)."""
    seq, default_offsets = opened or open_named(sequence, format, **(calibration or {}))
    path = seq.root
    offsets = tuple(offsets) if offsets else default_offsets
    if keyframes is None:
        frames = frames or FrameRange(str(path))
        pairs = select_keyframes(seq.cam_to_world, frames, policy, offsets, num_views, str(path), scene_depth,
                                 baseline_ratio)
    else:
        pairs = []
        for k in keyframes:
            if not 0 <= k < len(seq):
                raise IndexError(f"{path}: keyframe {k} outside the sequence's {len(seq)} frames")
            views = select_frames(seq.cam_to_world, k, policy, offsets, num_views, scene_depth=scene_depth,
                                  ratio=baseline_ratio)
            if not views:
                raise ValueError(f"{path}: the {policy} policy found no view for keyframe {k}")
            pairs.append((k, views))
    keys = ("image", "gt_depth", "tri_depth", "residual", "sqrt_hessian", "normals", "depth", "sigma",
            "irm_cost", "irm_converged", "kept_triangulation")
    out = {k: [] for k in keys}
    samples = keyframe_samples(seq, pairs, size, flow, raft, progress, f"evaluate {path.name}", flow_cache)
    for sample, flows, valid in samples:
        out["image"].append(sample["images"][0] / 255.0)
        out["gt_depth"].append(sample["gt_depth"])
        if refiner is None:
            tri = [np.asarray(x) for x in triangulate_sample(sample, flows, valid, scale_free)]
            for k, x in zip(("tri_depth", "residual", "sqrt_hessian"), tri):
                out[k].append(x)
            continue
        r = refiner(sample["images"][None], flows[None], valid[None], sample["K"][None],
                    sample["rel_poses"][None], sample["gt_depth"][None])
        for k in ("tri_depth", "residual", "sqrt_hessian", "normals"):
            out[k].append(r[k][0])
        out["irm_cost"].append(r["irm_cost"][:, 0])  # [K, (before, after)]
        out["irm_converged"].append(r["irm_converged"][:, 0])
        if "kept_triangulation" in r:  # the refiner's triangulation gate is on
            out["kept_triangulation"].append(r["kept_triangulation"][0])
        # Already clipped by the refiner to the keyframe's depth range (the DRN's depth head is
        # linear, REFERENCE §3): a negative or huge prediction scores as a bad depth, not a NaN log.
        out["depth"].append(r["depth"][:, 0])
        out["sigma"].append(sigma_scale * sigma_metres(r["log_scale"][-1, 0], out["depth"][-1][-1],
                                                       sigma_relative))
    arrays = {k: np.stack(v) if v else None for k, v in out.items()}
    extra = {k: arrays.pop(k) for k in ("irm_cost", "irm_converged", "kept_triangulation")}
    arrays["baseline"] = classical_baseline(arrays["tri_depth"], arrays["residual"], arrays["sqrt_hessian"],
                                            baseline["window"], baseline["weighting"])
    name = sequence if not str(sequence).startswith(("/", ".")) else path.name
    return KeyframeResults(name, [p[0] for p in pairs], [p[1] for p in pairs], **arrays,
                           extra={k: v for k, v in extra.items() if v is not None}, sigma_scale=sigma_scale)


def save_maps(res: KeyframeResults, path, K: np.ndarray, cam_to_world: np.ndarray) -> None:
    """Write one sequence's evaluated keyframes as an .npz (keyframes, image, gt, tri, refined
    (the last IRM step), sigma (metres, scaled), K [N, 3, 3] at the working size, cam_to_world),
    so that fusion or any other study can reuse the maps without running the network again."""
    arrays = {"keyframes": np.asarray(res.keyframes), "image": np.asarray(res.image, np.float32),
              "gt": np.asarray(res.gt_depth, np.float32), "tri": np.asarray(res.tri_depth, np.float32),
              "K": np.asarray(K, np.float32), "cam_to_world": np.asarray(cam_to_world, np.float64)}
    if res.depth is not None:
        arrays.update(refined=np.asarray(res.depth[:, -1], np.float32),
                      sigma=np.asarray(res.sigma, np.float32))
    np.savez_compressed(path, **arrays)


def evaluate_ranges(refiner, ranges, *, size, policy: str, offsets, num_views: int, flow: str, baseline: dict,
                    raft=None, sigma_relative: bool = False, progress: bool = True, sigma_scale: float = 1.0):
    """(summaries {name: summary}, results) of a refiner (`jaxmvd.pipeline.make_refiner`) on frame
    ranges of sequences; a range that is not the whole sequence is named NAME[START:STOP]."""
    summaries, results = {}, []
    for r in ranges:
        res = run_keyframes(r.sequence, r, size=size, policy=policy, offsets=offsets, num_views=num_views,
                            flow=flow, baseline=baseline, refiner=refiner, raft=raft,
                            sigma_relative=sigma_relative, progress=progress, sigma_scale=sigma_scale)
        if r.start > 0 or r.stop >= 0:
            res.name = f"{res.name}[{r.start}:{r.stop}]"
        summaries[res.name] = summarize(res)
        results.append(res)
    return summaries, results


def pool_results(results: list[KeyframeResults], name: str = "pooled") -> KeyframeResults:
    """Several sequences' keyframes as one: their summary averages metrics over every keyframe of
    every sequence (the paper's Table I over a dataset's scenes) and pools uncertainty pixels."""
    def cat(attr):
        parts = [getattr(r, attr) for r in results]
        return None if any(x is None for x in parts) else np.concatenate(parts)

    keyframes = [k for r in results for k in r.keyframes]
    views = [v for r in results for v in r.views]
    scales = {r.sigma_scale for r in results}
    if len(scales) > 1:
        raise ValueError(f"results to pool carry different sigma scales {sorted(scales)}")
    return KeyframeResults(name, keyframes, views,
                           *(cat(a) for a in ("image", "gt_depth", "tri_depth", "residual", "sqrt_hessian",
                                              "baseline", "normals", "depth", "sigma")),
                           sigma_scale=scales.pop())


def _scored_errors(res: KeyframeResults) -> tuple[np.ndarray, np.ndarray]:
    """(|refined - GT|, sigma) on the scored pixels (GT and a triangulated depth)."""
    scored = (res.gt_depth > 0) & (res.tri_depth > 0)
    return np.abs(res.depth[:, -1] - res.gt_depth)[scored], res.sigma[scored]


def calibration(err: np.ndarray, sigma: np.ndarray, sigma_scale: float) -> dict:
    """The calibration block of a summary: of sigma as given (already scaled by sigma_scale),
    and of the raw sigma (divided back)."""
    raw = sigma / sigma_scale
    return {"coverage": laplace_coverage(err, sigma), "nll": laplace_nll(err, sigma),
            "sigma_scale": float(sigma_scale), "reliability": reliability(err, sigma),
            "raw": {"coverage": laplace_coverage(err, raw), "nll": laplace_nll(err, raw)}}


def fit_calibration(results: list[KeyframeResults]) -> dict:
    """The post-hoc sigma scale (NLL-optimal, closed form) on the scored pixels of refined
    `results` (evaluated unscaled), with what it was fitted on and the NLL before and after."""
    if not results or any(r.sigma is None for r in results):
        raise ValueError("calibration needs refined results with a sigma")
    if any(r.sigma_scale != 1.0 for r in results):
        raise ValueError("fit the sigma scale on unscaled results (sigma_scale 1)")
    err, sigma = (np.concatenate(x) for x in zip(*(_scored_errors(r) for r in results)))
    if not err.size:
        raise ValueError("no calibration pixel has both GT and a triangulated depth")
    scale = fit_sigma_scale(err, sigma)
    return {"sigma_scale": scale, "fitted_on": [r.name for r in results],
            "keyframes": sum(len(r.keyframes) for r in results), "pixels": int(err.size),
            "nll_raw": laplace_nll(err, sigma), "nll": laplace_nll(err, scale * sigma),
            "coverage_raw": laplace_coverage(err, sigma), "coverage": laplace_coverage(err, scale * sigma)}


def summarize(res: KeyframeResults) -> dict:
    """The JSON summary of one sequence (schema of `evaluate.py --json`)."""
    gt_valid = res.gt_depth > 0
    scored = gt_valid & (res.tri_depth > 0)
    if not scored.any():
        raise ValueError(f"{res.name}: no keyframe pixel has both GT and a triangulated depth: no "
                         "parallax between the keyframes and their views (a static camera, copied "
                         "poses?), or no overlap; `jaxmvd check` shows the views' baselines")
    coverage = 100.0 * scored.sum() / gt_valid.sum()

    def row(pred, mask, cover):
        return {**depth_metrics(pred, res.gt_depth, mask), "coverage": float(cover)}

    out = {"keyframes": res.keyframes, "triangulated": row(res.tri_depth, scored, coverage),
           "baseline": row(res.baseline, scored, coverage)}
    if res.depth is None:
        return out
    refined = res.depth[:, -1]
    out["refined"] = row(refined, scored, coverage)
    out["refined_dense"] = row(refined, gt_valid, 100.0)
    if "kept_triangulation" in res.extra:  # % of the scored pixels where the gate kept the triangulation
        out["refined"]["kept_triangulation"] = float(100.0 * res.extra["kept_triangulation"][scored].mean())
    out["rmse_per_iteration"] = [depth_metrics(res.depth[:, k], res.gt_depth, scored)["rmse"]
                                 for k in range(res.depth.shape[1])]
    err, sigma = _scored_errors(res)
    sp = sparsification(refined, res.gt_depth, res.sigma, scored)
    sp_res = sparsification(refined, res.gt_depth, res.residual, scored)
    out["uncertainty"] = {
        "rmse_kept": kept_rmse(err, res.sigma[scored], KEPT),
        "oracle_kept": kept_rmse(err, err, KEPT),
        "residual_kept": kept_rmse(err, res.residual[scored], KEPT),
        "ause": sp["ause"],
        "ause_residual": sp_res["ause"],
        "calibration": calibration(err, sigma, res.sigma_scale),
        "curve": {"fractions": sp["fractions"].tolist(), "sigma": sp["curve"].tolist(),
                  "oracle": sp["oracle"].tolist(), "residual": sp_res["curve"].tolist()},
    }
    return out


ROW_COLUMNS = ("abs_rel", "sq_rel", "rmse", "log_rmse", "irmse", "sc_inv", "mad", "delta_1.05",
               "delta_1.10", "delta_1.25", "delta_1.25^2", "delta_1.25^3", "coverage")


def format_tables(summaries: dict, size, baseline: dict) -> str:
    """Markdown: the protocol, the metric rows and the uncertainty table of every sequence."""
    lines = [PROTOCOL.format(h=size[0], w=size[1], **baseline), "",
             "| sequence | depth | " + " | ".join(ROW_COLUMNS) + " | n |",
             "|---" * (len(ROW_COLUMNS) + 3) + "|"]
    for name, s in summaries.items():
        for key in ("triangulated", "baseline", "refined", "refined_dense"):
            if key not in s:
                continue
            cells = [f"{s[key][c]:.1f}" if c.startswith(("delta", "coverage")) else f"{s[key][c]:.3f}"
                     for c in ROW_COLUMNS]
            label = "refined (all GT pixels)" if key == "refined_dense" else key
            lines.append(f"| {name} | {label} | " + " | ".join(cells) + f" | {len(s['keyframes'])} |")
    if any("uncertainty" in s for s in summaries.values()):
        lines += ["", "RMSE (m) of the least-uncertain share of pixels kept; AUSE (RMSE, normalised):", "",
                  "| sequence | ranking | " + " | ".join(f"{p} %" for p in KEPT) + " | AUSE |",
                  "|---" * (len(KEPT) + 3) + "|"]
        for name, s in summaries.items():
            u = s.get("uncertainty")
            if u is None:
                continue
            for label, key, ause in (("predicted sigma", "rmse_kept", u["ause"]),
                                     ("triangulation residual", "residual_kept", u["ause_residual"]),
                                     ("oracle (true error)", "oracle_kept", 0.0)):
                lines.append(f"| {name} | {label} | " + " | ".join(f"{u[key][str(p)]:.3f}" for p in KEPT)
                             + f" | {ause:.3f} |")
        lines += ["", "Calibration: % of pixels inside the central 50 / 80 / 90 % Laplace intervals of sigma "
                  "(calibrated: those numbers), NLL (nats per pixel); raw = before the post-hoc scale:", "",
                  "| sequence | sigma scale | " + " | ".join(f"{p} %" for p in COVERAGE_LEVELS)
                  + " | NLL | raw " + " | raw ".join(f"{p} %" for p in COVERAGE_LEVELS) + " | raw NLL |",
                  "|---" * (2 * len(COVERAGE_LEVELS) + 4) + "|"]
        for name, s in summaries.items():
            c = s.get("uncertainty", {}).get("calibration")
            if c is not None:
                lines.append(f"| {name} | {c['sigma_scale']:.3f} | "
                             + " | ".join(f"{c['coverage'][str(p)]:.1f}" for p in COVERAGE_LEVELS)
                             + f" | {c['nll']:.3f} | "
                             + " | ".join(f"{c['raw']['coverage'][str(p)]:.1f}" for p in COVERAGE_LEVELS)
                             + f" | {c['raw']['nll']:.3f} |")
        lines += ["", "RMSE (m) at every IRM step k = 0..K (same pixels):", ""]
        for name, s in summaries.items():
            if "rmse_per_iteration" in s:
                lines.append(f"- {name}: " + ", ".join(f"{v:.3f}" for v in s["rmse_per_iteration"]))
        lines += ["", "Refined vs the triangulation and the baseline; uncertainty vs the oracle:", ""]
        for name, s in summaries.items():
            if "uncertainty" in s:
                g = gains(s)
                lines.append(
                    f"- {name}: RMSE x{g['rmse_vs_triangulated']:.2f} of triangulated, "
                    f"x{g['rmse_vs_baseline']:.2f} of baseline; abs_rel x{g['abs_rel_vs_triangulated']:.2f}; "
                    f"delta_1.25 {g['delta_1.25_minus_triangulated']:+.1f} points; sigma earns "
                    f"{100 * g['share_of_oracle_gain_90']:.0f} % of the oracle's RMSE gain at 90 % kept "
                    f"({100 * g['uncertainty_gain_90']:.1f} of {100 * g['oracle_gain_90']:.1f} %); AUSE "
                    f"{s['uncertainty']['ause']:.3f} vs {s['uncertainty']['ause_residual']:.3f} by residual"
                    + (f"; the triangulation kept at {s['refined']['kept_triangulation']:.0f} % of the pixels"
                       if "kept_triangulation" in s["refined"] else ""))
    return "\n".join(lines)


def gains(s: dict) -> dict:
    """What refinement buys, as ratios to the triangulation and the baseline, and the share of
    the oracle's RMSE gain at 90 % kept that the predicted uncertainty earns."""
    t, b, r, u = s["triangulated"], s["baseline"], s["refined"], s["uncertainty"]
    gain = 1 - u["rmse_kept"]["90"] / u["rmse_kept"]["100"]
    oracle = 1 - u["oracle_kept"]["90"] / u["oracle_kept"]["100"]
    return {"rmse_vs_triangulated": r["rmse"] / t["rmse"], "rmse_vs_baseline": r["rmse"] / b["rmse"],
            "abs_rel_vs_triangulated": r["abs_rel"] / t["abs_rel"],
            "delta_1.25_minus_triangulated": r["delta_1.25"] - t["delta_1.25"],
            "uncertainty_gain_90": gain, "oracle_gain_90": oracle,
            "share_of_oracle_gain_90": gain / oracle if oracle > 0 else float("nan"),
            "ause_minus_residual_ause": u["ause"] - u["ause_residual"]}


def json_summary(summaries: dict) -> dict:
    """The `--json` schema: {sequence: {triangulated, baseline, refined, uncertainty, ...}}."""
    out = {}
    for name, s in summaries.items():
        entry = {k: v for k, v in s.items() if k != "uncertainty"}
        if "uncertainty" in s:
            entry["uncertainty"] = {k: v for k, v in s["uncertainty"].items() if k != "curve"}
            entry["gains"] = gains(s)
        out[name] = entry
    return out
