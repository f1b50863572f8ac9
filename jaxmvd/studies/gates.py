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

And a learned soft gate (`fit_learned_gate`): weight w = sigmoid(theta . features + b) on the
triangulated depth, 1 - w on the refined, the features the logs of the triangulation's own
relative error, sigma / refined and |refined - triangulated| / triangulated, fitted by least
squares (or L1 of log depth) on splits that are not evaluated: the training source's calibration
frames, synthetic scenes (a source the network never saw, allowed for training), or both.
"""

from __future__ import annotations

import copy

import numpy as np
from scipy.optimize import minimize

from jaxmvd.data.dataset import parse_sources
from jaxmvd.evaluation.refined import evaluate_ranges
from jaxmvd.metrics import depth_metrics
from jaxmvd.pipeline import triangulation_error
from jaxmvd.pipeline.keyframe import gate_mask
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
    if kind == "tri_rel":  # the pipeline's own gate (its test in float32, as the refiner runs it)
        kept = np.asarray(gate_mask(tri, res, sqrt_h, k))
        return np.where(kept, tri, ref), float(kept[has].mean())
    keep = {"sigma": lambda: np.abs(ref - tri) <= k * sigma, "residual": lambda: res <= k * tri,
            "tri_vs_sigma": lambda: tri_sigma <= k * sigma}[kind]()
    keep &= has
    return np.where(keep, tri, ref), float(keep[has].mean())


FEATURES = ("tri_rel", "sigma_rel", "change_rel")
LEARNED = {"tri_rel:l2": ((0,), "l2"), "tri_rel:log_l1": ((0,), "log_l1"),
           "all:l2": ((0, 1, 2), "l2"), "all:log_l1": ((0, 1, 2), "log_l1")}


def gate_features(a: dict) -> tuple[np.ndarray, np.ndarray]:
    """([N, H, W, 3] FEATURES, pixels with a triangulated depth) of arrays `a`."""
    tri, ref = a["tri_depth"], a["refined"]
    has = tri > 0
    t = np.where(has, tri, 1.0)  # guard: no triangulation, no ratio (those pixels keep the refined)
    # triangulation_error is at most the depth (no parallax: as large as the depth itself)
    tri_rel = np.asarray(triangulation_error(tri, a["residual"], a["sqrt_hessian"])) / t
    sigma_rel = a["sigma"] / np.maximum(ref, 1e-3)
    change_rel = np.abs(ref - tri) / t
    # logs of ratios floored away from 0, so that every feature is finite
    f = np.stack([np.log(np.maximum(tri_rel, 1e-4)), np.log(np.maximum(sigma_rel, 1e-4)),
                  np.log(change_rel + 1e-3)], axis=-1)
    return np.where(has[..., None], f, 0.0), has


def learned_gate_depth(a: dict, theta: np.ndarray, features=(0, 1, 2)) -> tuple[np.ndarray, float]:
    """(depth, mean weight on the triangulation) of the soft gate `theta` (weights, then bias)."""
    f, has = gate_features(a)
    z = np.clip(f[..., list(features)] @ theta[:-1] + theta[-1], -50, 50)  # no exp overflow
    w = np.where(has, 1 / (1 + np.exp(-z)), 0.0)
    return w * a["tri_depth"] + (1 - w) * a["refined"], float(w[has].mean())


def fit_learned_gate(a: dict | list[dict], features=(0, 1, 2), loss: str = "l2") -> np.ndarray:
    """The soft gate's theta minimising the mean squared depth error ("l2") or mean |log(depth /
    GT)| ("log_l1", smoothed) over arrays `a`'s pixels with GT and a triangulation (a list of
    arrays: each set weighs the same, whatever its pixel count); the best of three starts (bias
    -2, 0, 2: mostly refined, even, mostly triangulated)."""
    parts = []
    for arrays in a if isinstance(a, (list, tuple)) else [a]:
        f, has = gate_features(arrays)
        m = has & (arrays["gt_depth"] > 0)
        if not m.any():
            raise ValueError("the gate's fitting frames hold no pixel with GT and a triangulated depth")
        parts.append((f[m][:, list(features)], *(arrays[k][m] for k in ("tri_depth", "refined", "gt_depth"))))
    x, tri, ref, gt = (np.concatenate([p[i] for p in parts]).astype(np.float64) for i in range(4))
    weight = np.concatenate([np.full(len(p[1]), 1.0 / (len(p[1]) * len(parts))) for p in parts])

    def objective(theta):
        w = 1 / (1 + np.exp(-np.clip(x @ theta[:-1] + theta[-1], -50, 50)))
        depth = w * tri + (1 - w) * ref
        if loss == "l2":
            r = depth - gt
            value, d_depth = r * r, 2 * r
        elif loss == "log_l1":
            r = np.log(depth / gt)
            value = np.sqrt(r * r + 1e-4)
            d_depth = r / value / depth
        else:
            raise ValueError(f"unknown gate loss {loss!r}: l2 or log_l1")
        d_z = weight * d_depth * (tri - ref) * w * (1 - w)
        return weight @ value, np.concatenate([x.T @ d_z, [d_z.sum()]])

    fits = [minimize(objective, np.r_[np.zeros(len(features)), b], jac=True, method="L-BFGS-B")
            for b in (-2.0, 0.0, 2.0)]
    return min(fits, key=lambda r: r.fun).x


def learned_study(collected: dict[str, dict], fit_on: str | tuple[str, ...]) -> tuple[dict, dict]:
    """({split: {"learned@FIT_ON:NAME": scores + "kept"}}, {NAME: the fit}) of every LEARNED
    gate, fitted on collected[fit_on] (several splits: each weighs the same; FIT_ON "a+b") and
    scored on every split."""
    splits = (fit_on,) if isinstance(fit_on, str) else tuple(fit_on)
    fit_on = "+".join(splits)
    rows, fits = {}, {}
    for name, (features, loss) in LEARNED.items():
        theta = fit_learned_gate([collected[k] for k in splits], features, loss)
        fits[name] = {"features": [FEATURES[i] for i in features], "loss": loss, "theta": theta.tolist()}
        for split, a in collected.items():
            depth, kept = learned_gate_depth(a, theta, features)
            rows.setdefault(split, {})[f"learned@{fit_on}:{name}"] = {**_scores(a, depth), "kept": kept}
    return rows, fits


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


def collect_run(member, config: dict, extra: dict | None = None) -> dict[str, dict]:
    """`collect` on a transfer config's (a dict) calibration frames ("calibrate"), held-out frames
    ("own") and `transfer.targets` ("target"), and `extra` {split: data list}."""
    config = copy.deepcopy(config)
    targets = parse_sources(transfer_section(config)["targets"])
    d = settings_from_dict(config).data
    extra = {k: parse_sources(v) for k, v in (extra or {}).items()}
    return collect(member, d, {"calibrate": d.calibrate, "own": d.eval, "target": targets, **extra})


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
        if split.startswith("_"):  # not a split (e.g. the learned gates' fits)
            continue
        t = rows["triangulated"]
        for name, m in rows.items():
            kept = f"{100 * m['kept']:.0f} %" if "kept" in m else "-"
            lines.append(f"| {split} | {name} | {m['rmse'] / t['rmse']:.3f}x "
                         f"| {m['abs_rel'] / t['abs_rel']:.3f}x | {m['delta_1.05'] - t['delta_1.05']:+.1f} "
                         f"| {m['delta_1.25'] - t['delta_1.25']:+.1f} | {kept} |")
    return "\n".join(lines)
