"""Views chosen from the poses: the scene depth that the `baseline` policy's targets are relative
to, estimated from the images and poses alone (no GT), and the policy a command uses by default.

A catalogue sequence keeps its measured fixed offsets; any other sequence gets `baseline` views
(`jaxmvd.geometry.select_frames`): baseline / scene depth near BASELINE_RATIOS, whatever the
frame rate or the camera's speed. The scene depth is one number per sequence: the median over a
few probe keyframes of their scale (`jaxmvd.geometry.keyframe_scale`), each triangulated from
the one candidate view (frames 1, 2, 4, ... away) whose DIS triangulation is best conditioned
(the smallest median relative error residual / (sqrt_hessian * depth), as the gate's test).

The ratio itself can be chosen per sequence too (`choose_ratio`, `--baseline-ratio auto`): the
candidate whose views give the probe keyframes the largest share of usable pixels, those that
pass the gate's test with a DIS flow that is forward-backward consistent in every view.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxmvd.data.sample import build_sample
from jaxmvd.geometry import pose_distance, select_frames, triangulate_relative
from jaxmvd.geometry.frames import MAX_VIEW_ROTATION
from jaxmvd.pipeline.flow import compute_flows, dis_flow
from jaxmvd.pipeline.keyframe import RELATIVE_DEPTH_RANGE, triangulate_sample

PROBES = 5
PROBE_OFFSETS = (1, 2, 4, 8, 16, 32, 64)
MIN_VALID = 0.5  # a probe view must triangulate at least this share of the pixels
# choose_ratio: the candidates (around BASELINE_RATIO), the gate's test a usable pixel passes (the
# default recipe's gate), and how far (pixels) a flow may miss its start there and back.
CANDIDATE_RATIOS = (0.007, 0.01, 0.014, 0.02, 0.028, 0.04)
USABLE_TEST = 0.2
FB_PIXELS = 1.0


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


def _probe_keyframes(seq, probes: int) -> list[int]:
    return sorted({int(round(x)) for x in np.linspace(0, len(seq) - 1, probes + 2)[1:-1]})


def scene_depth(seq, size=(240, 320), flow: str = "dis", probes: int = PROBES) -> float:
    """The sequence's scene depth (metres, in its poses' units) from `probes` keyframes spread
    over it; a ValueError naming the sequence when none has parallax (a static camera)."""
    refs = _probe_keyframes(seq, probes)
    scales = [p[0] for p in (probe_depth(seq, r, size, flow) for r in refs) if p is not None]
    if not scales:
        if same_pose_everywhere(seq.cam_to_world):
            raise ValueError(f"{seq.root}: all {len(seq)} frames have one and the same camera position "
                             "(copied poses, or a camera that never moved), so no views give parallax "
                             "and nothing can be triangulated; each frame needs its own pose")
        raise ValueError(f"{seq.root}: no probe keyframe ({refs}) triangulates with any view up to "
                         f"{PROBE_OFFSETS[-1]} frames away: no parallax (a static camera?) or no overlap; "
                         "choose views with --offsets")
    return float(np.median(scales))


def scene_depth_or_none(seq, size=(240, 320), flow: str = "dis") -> float | None:
    """`scene_depth`, or None where no probe keyframe has parallax (a static camera)."""
    try:
        return scene_depth(seq, size, flow)
    except ValueError:
        return None


# A view nearer to its keyframe than this share of the scene depth is left out of the
# triangulation: DIS flow there triangulated 0.29-0.59x the true depth (median; abs_rel 0.47-0.68,
# 19 pairs below 0.003 of the shared sequences, against 0.92x / 0.32 at 0.003-0.005;
# docs/sequences.md), and identical poses gave 1e-15 m with a sigma of 1e-16 m.
MIN_PARALLAX_RATIO = 0.003


def parallax_views(cam_to_world, ref: int, views, depth: float | None) -> np.ndarray:
    """[V] bool: the views of keyframe `ref` whose camera-centre distance from it is at least
    MIN_PARALLAX_RATIO of the scene depth `depth` (pose units); with the depth unknown (None),
    only views at the keyframe's own camera centre are left out. Camera centres, not relative
    poses: identical poses give exactly 0 (inv(T_v) T_ref keeps ~1e-16 of round-off)."""
    centres = np.asarray(cam_to_world)[:, :3, 3]
    dist = np.linalg.norm(centres[list(views)] - centres[ref], axis=-1)
    if depth is None or not np.isfinite(depth) or depth <= 0:
        return dist > 0
    return dist >= MIN_PARALLAX_RATIO * depth


def same_pose_everywhere(cam_to_world) -> bool:
    """True when every frame has one and the same camera centre (copied poses, a camera that
    never moved): no choice of views can give parallax."""
    centres = np.asarray(cam_to_world)[:, :3, 3]
    return bool(np.all(centres == centres[0]))


def forward_backward_ok(image_ref: np.ndarray, image_view: np.ndarray,
                        forward: np.ndarray | None = None) -> np.ndarray:
    """[H, W] bool: the DIS flow from the keyframe to the view, then the view's flow back at the
    landing point (bilinear), returns within FB_PIXELS of its start; a landing point off the
    view is not consistent. `forward`: the keyframe's flow if already computed."""
    import cv2

    h, w = image_ref.shape[:2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    forward = dis_flow(image_ref, image_view) if forward is None else forward
    x, y = u + forward[..., 0], v + forward[..., 1]
    back = cv2.remap(dis_flow(image_view, image_ref), x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    return inside & (np.linalg.norm(forward + back, axis=-1) <= FB_PIXELS)


def usable_share(sample: dict, flows: np.ndarray, fb_ok: np.ndarray) -> float:
    """Share of the keyframe's pixels triangulated (the scale-free gate) with the gate's test
    residual / (sqrt_hessian * depth) <= USABLE_TEST and a consistent flow in every view."""
    tri = triangulate_sample(sample, flows, np.ones(flows.shape[:-1], bool), scale_free=True)
    d, res, sh = (np.asarray(x) for x in (tri.depth, tri.residual, tri.sqrt_hessian))
    has = (d > 0) & (sh > 0)
    test = np.where(has, res / np.where(has, sh * d, 1.0), np.inf)
    return float(np.mean((test <= USABLE_TEST) & fb_ok.all(0)))


def choose_ratio(seq, depth: float, size=(240, 320), ratios=CANDIDATE_RATIOS, probes: int = PROBES,
                 num_views: int = 4) -> tuple[float, dict]:
    """(ratio, {ratio: mean usable share over the probe keyframes}): the `baseline` policy's
    ratio for this sequence, the candidate whose views leave the most usable pixels (DIS flow;
    GT is never read). Candidates often pick the same views: each keyframe's view set is
    triangulated once, and each keyframe-view flow computed once."""
    flows, share_of = {}, {}

    def flow_pair(images, ref, view, i):
        if (ref, view) not in flows:
            forward = dis_flow(images[0], images[1 + i])
            flows[ref, view] = forward, forward_backward_ok(images[0], images[1 + i], forward)
        return flows[ref, view]

    def share(ref, views):
        if not views:
            return 0.0
        if (ref, tuple(views)) not in share_of:
            sample = build_sample(seq, ref, views, size)
            pairs = [flow_pair(sample["images"], ref, view, i) for i, view in enumerate(views)]
            share_of[ref, tuple(views)] = usable_share(sample, np.stack([p[0] for p in pairs]),
                                                       np.stack([p[1] for p in pairs]))
        return share_of[ref, tuple(views)]

    shares = {ratio: float(np.mean([share(ref, select_frames(seq.cam_to_world, ref, "baseline",
                                                             num_views=num_views, scene_depth=depth,
                                                             ratio=ratio))
                                    for ref in _probe_keyframes(seq, probes)]))
              for ratio in ratios}
    return max(shares, key=shares.get), shares
