"""Evaluate triangulated depth (no learning) on posed RGB-D sequences.

For keyframes spread over a sequence, neighbours chosen by a frame-selection policy, and flow
from a chosen source, triangulate (REFERENCE §2.3) and score against GT depth with the
reference's protocol. Flow sources are `jaxmvd.pipeline`'s: "gt" (the flow the keyframe's GT
depth and the GT poses induce: an upper bound that checks the geometry on real poses), "dis"
(OpenCV DIS optical flow, the classical baseline), "raft" / "raft_flip" (given a network).
"""

from __future__ import annotations

from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from jaxmvd.data import build_sample
from jaxmvd.geometry import select_frames
from jaxmvd.metrics import depth_metrics
from jaxmvd.pipeline import compute_flows, triangulate_sample


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation (Pearson correlation of the ranks; ties are rare in floats)."""
    if len(x) < 3:
        return float("nan")
    rx = np.argsort(np.argsort(x)).astype(np.float64)
    ry = np.argsort(np.argsort(y)).astype(np.float64)
    return float(np.corrcoef(rx, ry)[0, 1])


@dataclass
class TriangulationResult:
    """Per-keyframe triangulations of one (sequence, policy, flow source) setting."""

    depth: np.ndarray  # [F, H, W] triangulated, 0 = invalid
    residual: np.ndarray
    sqrt_hessian: np.ndarray
    gt: np.ndarray
    keyframes: list[int]
    views: list[list[int]]

    def summary(self) -> dict[str, float]:
        valid_gt = self.gt > 0
        evaluated = valid_gt & (self.depth > 0)
        out = depth_metrics(self.depth, self.gt, mask=evaluated, average="image")
        out["coverage"] = 100.0 * evaluated.sum() / max(valid_gt.sum(), 1)
        error = np.abs(self.depth - self.gt)
        out["spearman_residual"] = spearman(self.residual[evaluated], error[evaluated])
        # A large Hessian means confidence: correlate its negative with the error.
        out["spearman_neg_sqrt_hessian"] = spearman(-self.sqrt_hessian[evaluated], error[evaluated])
        out["keyframes"] = len(self.keyframes)
        return out


def spread_keyframes(num_frames: int, count: int, margin: int) -> list[int]:
    """`count` keyframes evenly over [margin, num_frames - 1 - margin]."""
    lo, hi = margin, num_frames - 1 - margin
    if hi < lo:
        raise ValueError(f"a sequence of {num_frames} frames has no keyframe {margin} frames from both ends")
    return sorted({int(round(x)) for x in np.linspace(lo, hi, count)})


def evaluate_triangulation(
    seq,
    keyframes: SequenceABC[int],
    policy: str,
    source: str,
    size=(240, 320),
    offsets=(-10, -5, 5, 10),
    num_views: int = 4,
    progress: bool = True,
    raft=None,
) -> TriangulationResult:
    """Triangulate each keyframe of `seq` with views from `policy` and flows from `source`."""
    depths, residuals, hessians, gts, views = [], [], [], [], []
    for ref in tqdm(keyframes, desc=f"{seq.root.name} {policy}/{source}", disable=not progress,
                    leave=False):
        neighbours = select_frames(seq.cam_to_world, ref, policy, offsets, num_views)
        if not neighbours:
            raise ValueError(f"{seq.root} keyframe {ref}: the {policy} policy selected no frame")
        sample = build_sample(seq, ref, neighbours, size)
        tri = triangulate_sample(sample, *compute_flows(sample, source, raft))
        depths.append(np.asarray(tri.depth))
        residuals.append(np.asarray(tri.residual))
        hessians.append(np.asarray(tri.sqrt_hessian))
        gts.append(sample["gt_depth"])
        views.append(neighbours)
    return TriangulationResult(np.stack(depths), np.stack(residuals), np.stack(hessians),
                               np.stack(gts), list(keyframes), views)
