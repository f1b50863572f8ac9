"""Evaluate triangulated depth (no learning) on posed RGB-D sequences.

For keyframes spread over a sequence, neighbours chosen by a frame-selection policy, and flow
from a chosen source, triangulate (REFERENCE §2.3) and score against GT depth with the
reference's protocol. Flow sources: "gt" (the flow the keyframe's GT depth and the GT poses
induce: an upper bound that checks the geometry on real poses) and "dis" (OpenCV DIS optical
flow, the classical baseline).
"""

from __future__ import annotations

from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from jaxmvd.data import build_sample
from jaxmvd.geometry import flow_from_depth, select_frames, triangulate
from jaxmvd.metrics import depth_metrics

FLOW_SOURCES = ("gt", "dis")


@jax.jit
def _gt_flows(depth, K, rel_poses):
    return jax.vmap(flow_from_depth, in_axes=(None, None, 0))(depth, K, rel_poses)


_triangulate = jax.jit(triangulate)


def dis_flow(image_ref: np.ndarray, image_view: np.ndarray) -> np.ndarray:
    """OpenCV DIS flow (medium preset) from the keyframe to a view, float32 [H, W, 2] pixels."""
    gray = [cv2.cvtColor(np.clip(im, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
            for im in (image_ref, image_view)]
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    return dis.calc(gray[0], gray[1], None).astype(np.float32)


def flows_for(sample: dict, source: str) -> np.ndarray:
    """Flows [V, H, W, 2] from the keyframe to each view of a sample."""
    if source == "gt":
        return np.asarray(_gt_flows(sample["depth"], sample["K"], sample["rel_poses"]))
    if source == "dis":
        return np.stack([dis_flow(sample["images"][0], im) for im in sample["images"][1:]])
    raise ValueError(f"unknown flow source {source!r}; use one of {FLOW_SOURCES}")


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
) -> TriangulationResult:
    """Triangulate each keyframe of `seq` with views from `policy` and flows from `source`."""
    depths, residuals, hessians, gts, views = [], [], [], [], []
    for ref in tqdm(keyframes, desc=f"{seq.root.name} {policy}/{source}", disable=not progress,
                    leave=False):
        neighbours = select_frames(seq.cam_to_world, ref, policy, offsets, num_views)
        if not neighbours:
            raise ValueError(f"{seq.root} keyframe {ref}: the {policy} policy selected no frame")
        sample = build_sample(seq, ref, neighbours, size)
        flows = flows_for(sample, source)
        tri = _triangulate(jnp.asarray(flows), sample["K"], sample["rel_poses"])
        depths.append(np.asarray(tri.depth))
        residuals.append(np.asarray(tri.residual))
        hessians.append(np.asarray(tri.sqrt_hessian))
        gts.append(sample["depth"])
        views.append(neighbours)
    return TriangulationResult(np.stack(depths), np.stack(residuals), np.stack(hessians),
                               np.stack(gts), list(keyframes), views)
