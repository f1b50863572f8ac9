"""DeMoN's two-view benchmark scored as DPSNet scores it (Im et al., ICLR 2019, `test.py`).

A split is a root of pair folders in DPSNet's layout (`NAME_test_NNNNN/{0000,0001}.{jpg,npy}`,
`cam.txt`, `poses.txt`; `jaxmvd.data.readers.read_demon`) with DeMoN's list `test_NAME.txt`.
The protocol, as DPSNet's code and the published tables:

- every view of every pair is the target once, the other view its source (160 samples for the
  80 SUN3D pairs);
- ground truth at the files' own resolution (640x480), pixels with 0.5 <= z <= 10 and finite;
- the prediction (made at the working size) resized to the GT bilinearly, neither clipped nor
  scaled; the triangulated and baseline rows, which have holes, only where all four pixels the
  bilinear resize reads are valid;
- eight metrics per image (DPSNet's `compute_errors_test`), then the plain mean over samples.

Rows: `triangulated` (on its own pixels; `coverage` = its share of the masked GT pixels),
`baseline` (the classical confidence-weighted median, on its own pixels), `refined` (every
masked pixel), `gt_median` (each image's median masked GT as a constant: the protocol's anchor,
abs_rel 0.2323 and delta_1.25 63.96 % on the SUN3D split). Every sample counts in `refined` and
`gt_median`; a row on its own pixels averages over the samples that have any (`n`), and
`no_pixels` counts the others. A sample whose triangulation is empty still gets the DRN's depth:
with nothing triangulated, the scale-free DRN's keyframe scale is 1 (pose units), so that depth is
a guess in the poses' units; it is scored as it is, a failure.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from jaxmvd.metrics import laplace_coverage, sparsification

DPSNET_METRICS = ("abs_rel", "abs_diff", "sq_rel", "rmse", "rmse_log", "delta_1.25", "delta_1.25^2",
                  "delta_1.25^3")
DPSNET_DEPTH = (0.5, 10.0)  # metres: DPSNet's mindepth, and the published tables' cap
ROWS = ("triangulated", "baseline", "refined", "refined_on_triangulated", "gt_median")


def dpsnet_mask(gt: np.ndarray) -> np.ndarray:
    """Pixels DPSNet scores: finite GT with 0.5 <= z <= 10."""
    lo, hi = DPSNET_DEPTH
    return np.isfinite(gt) & (gt >= lo) & (gt <= hi)


def dpsnet_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """DPSNet's `compute_errors_test` of 1-D arrays of predicted and GT depth (> 0); deltas in %."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    thresh = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "abs_diff": float(np.mean(np.abs(diff))),
        "sq_rel": float(np.mean(diff ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "delta_1.25": float(100 * np.mean(thresh < 1.25)),
        "delta_1.25^2": float(100 * np.mean(thresh < 1.25 ** 2)),
        "delta_1.25^3": float(100 * np.mean(thresh < 1.25 ** 3)),
    }


def resize_to(pred: np.ndarray, shape, holes: bool = False) -> np.ndarray:
    """`pred` [h, w] resized bilinearly to (H, W) (OpenCV, half-pixel centres, as PyTorch's
    align_corners=False). With `holes` (0 = no depth), a pixel keeps a value only where all
    four pixels it reads are valid, so no depth is blended with a hole (0 elsewhere)."""
    height, width = shape
    up = cv2.resize(np.asarray(pred, np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
    if not holes:
        return up
    support = cv2.resize((np.asarray(pred) > 0).astype(np.float32), (width, height),
                         interpolation=cv2.INTER_LINEAR)
    return np.where(support > 1 - 1e-4, up, 0.0).astype(np.float32)


def score_sample(gt: np.ndarray, rows: dict[str, np.ndarray]) -> dict[str, dict]:
    """{row: metrics (+ coverage %, pixels)} of one sample; rows' depth at GT resolution, 0 =
    none (a row without any pixel is left out)."""
    mask = dpsnet_mask(gt)
    out = {}
    for row, pred in rows.items():
        scored = mask & (pred > 0)
        if not scored.any():
            continue
        out[row] = {**dpsnet_metrics(pred[scored], gt[scored]),
                    "coverage": float(100 * scored.sum() / max(mask.sum(), 1)), "pixels": int(scored.sum())}
    return out


def pool(samples: list[dict], rows=ROWS) -> dict[str, dict]:
    """The plain mean over samples of each row's metrics and coverage; `n` samples with the row,
    `no_pixels` samples without (a row on its own pixels: nothing there). The coverage is the mean
    over every sample (0 where none)."""
    out = {}
    for row in rows:
        have = [s[row] for s in samples if row in s]
        if not have and row not in ("triangulated", "baseline"):  # (a run without a refiner)
            continue
        entry = {k: float(np.mean([h[k] for h in have])) if have else float("nan") for k in DPSNET_METRICS}
        entry["coverage"] = float(np.sum([h["coverage"] for h in have]) / max(len(samples), 1))
        entry["n"] = len(have)
        entry["no_pixels"] = len(samples) - len(have)
        out[row] = entry
    return out


def uncertainty_rows(errors: list[np.ndarray], sigmas: list[np.ndarray], preds, gts) -> dict:
    """sigma's Laplace interval coverage (%, pooled pixels) and AUSE (RMSE sparsification) of the
    refined depth at GT resolution."""
    err, sigma = np.concatenate(errors), np.concatenate(sigmas)
    curve = sparsification(np.concatenate(preds), np.concatenate(gts), sigma)
    return {"coverage": laplace_coverage(err, sigma), "ause": float(curve["ause"])}


def evaluate_split(scenes, *, size, flow: str, baseline: dict, refiner=None, raft=None,
                   sigma_relative: bool = False, sigma_scale: float = 1.0, progress: bool = True,
                   log=print) -> dict:
    """Every pair folder (or opened pair sequence) of `scenes` scored with DPSNet's protocol (module
    docstring): {scene name: {"samples": [per-target rows]}, ..., "pooled": {row: pooled metrics,
    "uncertainty": ..., "seconds_per_sample": ...}}. `refiner` from `jaxmvd.pipeline.make_refiner`
    (None: the triangulation and baseline only)."""
    from tqdm.auto import tqdm

    from jaxmvd.data import open_sequence
    from jaxmvd.evaluation.refined import run_keyframes

    out, samples, errors, sigmas, preds, gts, seconds = {}, [], [], [], [], [], []
    steps = 0  # IRM steps the refiner returns (0: no refiner)
    for folder in tqdm(list(scenes), desc="DeMoN pairs", disable=not progress):
        # A pair folder, or a sequence already opened (e.g. with other poses)
        seq = folder if hasattr(folder, "cam_to_world") else open_sequence(folder, "demon")
        if not seq.has_depth:
            raise ValueError(f"{seq.root} has no depth maps (.npy): the benchmark scores against them")
        t = time.perf_counter()
        # Each view the target once, the other its source: offset +1, mirrored to -1 for view 1.
        res = run_keyframes(str(seq.root), None, size=size, policy="fixed", offsets=(1,), num_views=1,
                            flow=flow, baseline=baseline, refiner=refiner, raft=raft,
                            sigma_relative=sigma_relative, keyframes=list(range(len(seq))),
                            opened=(seq, (1,)), sigma_scale=sigma_scale, progress=False, scale_free=True)
        seconds.append((time.perf_counter() - t) / len(res.keyframes))
        scene = []
        for i, k in enumerate(res.keyframes):
            gt = seq[k].depth
            rows = {"triangulated": resize_to(res.tri_depth[i], gt.shape, holes=True),
                    "baseline": resize_to(res.baseline[i], gt.shape, holes=True)}
            mask = dpsnet_mask(gt)
            rows["gt_median"] = np.full(gt.shape, np.median(gt[mask]) if mask.any() else 0.0, np.float32)
            if res.depth is not None:
                refined = resize_to(res.depth[i, -1], gt.shape)
                rows["refined"] = refined
                # The refined depth where the triangulation has depth: the two on the same pixels
                # (does the refinement fall back to the triangulation, or make it worse?).
                rows["refined_on_triangulated"] = np.where(rows["triangulated"] > 0, refined, 0.0)
                steps = res.depth.shape[1]
                for step in range(steps - 1):  # every IRM step, on every masked pixel (the last: refined)
                    rows[f"refined_step{step}"] = resize_to(res.depth[i, step], gt.shape)
                rows[f"refined_step{steps - 1}"] = refined
                sigma = resize_to(res.sigma[i], gt.shape)
                errors.append(np.abs(refined - gt)[mask])
                sigmas.append(sigma[mask])
                preds.append(refined[mask])
                gts.append(gt[mask])
            scored = score_sample(gt, rows)
            scored["target"], scored["source"] = seq.names[k], [seq.names[v] for v in res.views[i]]
            scene.append(scored)
        out[seq.root.name] = {"samples": scene}
        samples += scene
    pooled = pool(samples)
    if steps:
        pooled["rmse_per_step"] = [float(np.mean([s[f"refined_step{k}"]["rmse"] for s in samples]))
                                   for k in range(steps)]
        for s in samples:  # kept per sample only as the pooled per-step RMSE
            for k in range(steps):
                s.pop(f"refined_step{k}")
    pairs = [(s["refined_on_triangulated"]["rmse"], s["triangulated"]["rmse"]) for s in samples
             if "refined_on_triangulated" in s and "triangulated" in s]
    if pairs:
        ratios = np.array([r / t for r, t in pairs])
        pooled["refined_over_triangulated_rmse"] = {
            "median": float(np.median(ratios)), "p90": float(np.percentile(ratios, 90)),
            "above_1.1_pct": float(100 * np.mean(ratios > 1.1)), "samples": len(ratios)}
    empty = sum("triangulated" not in s for s in samples)
    if empty:
        log(f"{empty} of {len(samples)} samples had no triangulated pixel (scored as they are in the rows "
            "with every pixel)")
    if errors:
        pooled["uncertainty"] = uncertainty_rows(errors, sigmas, preds, gts)
    pooled["samples"] = len(samples)
    pooled["no_triangulation"] = empty
    pooled["seconds_per_sample"] = float(np.median(seconds)) if seconds else None
    pooled["size"] = list(size)
    out["pooled"] = pooled
    return out


def format_table(pooled: dict, title: str = "") -> str:
    """A markdown table of the pooled rows (DPSNet's column order)."""
    head = ["row", *DPSNET_METRICS, "coverage %", "n"]
    lines = [title] if title else []
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in ROWS:
        if row not in pooled:
            continue
        r = pooled[row]
        cells = [f"{r[k]:.1f}" if k.startswith("delta") else f"{r[k]:.4f}" for k in DPSNET_METRICS]
        lines.append(f"| {row} | " + " | ".join(cells) + f" | {r['coverage']:.1f} | {r['n']} |")
    return "\n".join(lines)
