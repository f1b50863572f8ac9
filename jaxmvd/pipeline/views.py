"""Views chosen from the poses: the scene depth that the `baseline` policy's targets are relative
to, estimated from the images and poses alone (no GT), and the policy a command uses by default.

A catalogue sequence keeps its measured fixed offsets; any other sequence gets `baseline` views
(`jaxmvd.geometry.select_frames`): baseline / scene depth near BASELINE_RATIOS, whatever the
frame rate or the camera's speed. The scene depth is one number per sequence: the median over a
few probe keyframes of their scale (`jaxmvd.geometry.keyframe_scale`), each triangulated from
the one candidate view (frames 1, 2, 4, ... away) whose DIS triangulation is best conditioned
(the smallest median relative error residual / (sqrt_hessian * depth), as the gate's test).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxmvd.data.sample import build_sample
from jaxmvd.geometry import pose_distance, triangulate_relative
from jaxmvd.geometry.frames import MAX_VIEW_ROTATION
from jaxmvd.pipeline.flow import compute_flows
from jaxmvd.pipeline.keyframe import RELATIVE_DEPTH_RANGE

PROBES = 5
PROBE_OFFSETS = (1, 2, 4, 8, 16, 32, 64)
MIN_VALID = 0.5  # a probe view must triangulate at least this share of the pixels


@jax.jit
def _probe(flows, valid, K, rel_poses):
    """(keyframe scale, median relative error, share triangulated) of one view's triangulation;
    the relative error is the gate's test, residual / (sqrt_hessian * depth)."""
    tri, scale = triangulate_relative(flows, K, rel_poses, RELATIVE_DEPTH_RANGE, valid)
    has = tri.depth > 0
    rel = tri.residual / jnp.where(has & (tri.sqrt_hessian > 0), tri.sqrt_hessian * tri.depth, 1.0)
    rel = jnp.where(has & (tri.sqrt_hessian > 0), rel, jnp.nan)
    return scale, jnp.nanmedian(rel), jnp.mean(has)


def probe_depth(seq, ref: int, size=(240, 320), flow: str = "dis") -> tuple[float, int] | None:
    """(scale, view) of keyframe `ref` from its best-conditioned single view, or None when no
    candidate triangulates MIN_VALID of the pixels (no parallax, no overlap)."""
    best = None
    for offset in PROBE_OFFSETS:
        for view in (ref - offset, ref + offset):
            if not 0 <= view < len(seq):
                continue
            angle, dist = pose_distance(seq.cam_to_world[ref], seq.cam_to_world[view])
            if angle > MAX_VIEW_ROTATION or dist == 0:
                continue
            sample = build_sample(seq, ref, [view], size)
            flows, valid = compute_flows(sample, flow)
            scale, rel, share = (float(x) for x in _probe(jnp.asarray(flows), jnp.asarray(valid),
                                                           jnp.asarray(sample["K"]),
                                                           jnp.asarray(sample["rel_poses"])))
            if share >= MIN_VALID and np.isfinite(rel) and (best is None or rel < best[0]):
                best = (rel, scale, view)
    return None if best is None else (best[1], best[2])


def scene_depth(seq, size=(240, 320), flow: str = "dis", probes: int = PROBES) -> float:
    """The sequence's scene depth (metres, in its poses' units) from `probes` keyframes spread
    over it; a ValueError naming the sequence when none has parallax (a static camera)."""
    refs = sorted({int(round(x)) for x in np.linspace(0, len(seq) - 1, probes + 2)[1:-1]})
    scales = [p[0] for p in (probe_depth(seq, r, size, flow) for r in refs) if p is not None]
    if not scales:
        raise ValueError(f"{seq.root}: no probe keyframe ({refs}) triangulates with any view up to "
                         f"{PROBE_OFFSETS[-1]} frames away: no parallax (a static camera?) or no overlap; "
                         "choose views with --offsets")
    return float(np.median(scales))
