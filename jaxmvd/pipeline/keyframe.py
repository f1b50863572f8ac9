"""From a keyframe and its views to DRN inputs and refined depth: the one place the stages meet.

    flows (`flow.py`) -> triangulate (geometry) -> normals (`normals.py`) -> drn_inputs -> DRN

`make_refiner` compiles that chain (triangulation, normals, DRN) into one jitted function;
training caches the triangulation half (`triangulate_sample`) and feeds `drn_inputs` batches
to the DRN train step.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxmvd.data.sample import build_sample
from jaxmvd.geometry import Triangulation, triangulate, triangulate_relative
from jaxmvd.pipeline.flow import compute_flows
from jaxmvd.pipeline.normals import keyframe_normals

DEPTH_RANGE = (0.1, 10.0)  # REFERENCE §2.3: triangulated depths outside it are dropped
# The scale-free pipeline's gate, in units of each keyframe's scale (`keyframe_scale`, the median
# of its views' depths): at the 2 m median of the rooms measured here it is the reference's
# (0.1, 10) m; a 0.4 m tabletop keeps points from 2 cm and a hall's far walls stay in.
RELATIVE_DEPTH_RANGE = (0.05, 5.0)
STEP_KEYS = ("depth", "log_scale", "irm_cost", "irm_converged")  # outputs with a leading IRM-step axis
# A keyframe with less than this share of its pixels triangulated (a static camera, views without
# parallax) has nothing to refine: its sigma is "unknown" (`inference_outputs`).
MIN_TRIANGULATED = 0.01


def keyframe_samples(seq, pairs, size, flow: str | None = None, raft=None, progress: bool = True,
                     desc: str | None = None, flow_cache: dict | None = None):
    """Yield (sample, flows [V, H, W, 2], valid [V, H, W]) of every (keyframe, views) pair of a
    sequence at the working size (`build_sample`, then the flow source `flow`); flows and valid
    are None where `flow` is None (the samples alone are needed). `flow_cache`: a dict that keeps
    the flows of image-only sources (DIS, RAFT) by keyframe, views, size and source, for a study
    that runs the same images again (e.g. the sequence rescaled: the images, hence flows, stay)."""
    desc = desc or f"{seq.root.name} {flow or 'keyframes'}"
    for ref, views in tqdm(pairs, desc=desc, disable=not progress, leave=False):
        sample = build_sample(seq, ref, views, size)
        if flow is None:
            yield sample, None, None
            continue
        # GT flow is induced by the depth and poses: never taken from the cache.
        key = (str(seq.root), int(ref), tuple(views), tuple(size), flow) if flow != "gt" else None
        if flow_cache is None or key is None:
            yield (sample, *compute_flows(sample, flow, raft))
            continue
        if key not in flow_cache:
            flow_cache[key] = (sample["images"], compute_flows(sample, flow, raft))
        images, flows = flow_cache[key]
        if not np.array_equal(images, sample["images"]):
            raise ValueError(f"{seq.root} keyframe {ref}: its images changed since its flows were cached")
        yield (sample, *flows)


def pad_views(images, flows, valid, rel_poses, num_views: int):
    """(images [num_views+1, ...], flows, valid, rel_poses) of one keyframe with its V <=
    num_views views padded: a padded view is the keyframe's own image at the identity pose with no
    valid flow, so it adds nothing (`triangulate` leaves invalid views out, and the keyframe
    scale counts valid flows only). Keyframes of one sequence may have different view counts
    (the baseline policy); padded, they share one compiled program. NumPy."""
    count = len(flows)
    if count > num_views:
        raise ValueError(f"{count} views, more than the {num_views} to pad to")
    if count == num_views:
        return images, flows, valid, rel_poses
    pad = num_views - count
    images = np.concatenate([images, np.repeat(np.asarray(images[:1]), pad, 0)])
    flows = np.concatenate([flows, np.zeros((pad, *np.shape(flows)[1:]), np.asarray(flows).dtype)])
    valid = np.concatenate([valid, np.zeros((pad, *np.shape(valid)[1:]), bool)])
    eye = np.broadcast_to(np.eye(4, dtype=np.asarray(rel_poses).dtype), (pad, 4, 4))
    return images, flows, valid, np.concatenate([rel_poses, eye])


def sigma_metres(log_scale, depth, relative: bool):
    """The Laplace scale in metres of a DRN log-scale output: a model trained on the relative
    error predicts sigma / depth, so it is multiplied by the depth (the clipped one: the linear
    depth head may go negative)."""
    scale = np.exp(log_scale)
    return scale * depth if relative else scale


def check_gate(tau: float, name: str = "keep_triangulation") -> float:
    """tau as a float, or a ValueError naming `name` when it is not a relative error >= 0."""
    if not 0.0 <= tau < float("inf"):  # also refuses NaN
        raise ValueError(f"{name}={tau!r}: use a finite number >= 0 (0: off)")
    return float(tau)


def is_scale_free(depth_scale: str) -> bool:
    """True for the DRN form whose whole pipeline is scale-equivariant (`depth_scale="median"`):
    its triangulation gate and depth clip are relative to the keyframe's scale."""
    return depth_scale == "median"


def triangulate_keyframe(flows, K, rel_poses, flow_valid=None, scale_free: bool = False):
    """(Triangulation, depth range [..., 2]) of keyframes: the reference's metric gate
    DEPTH_RANGE, or with `scale_free` the gate RELATIVE_DEPTH_RANGE in units of each keyframe's
    scale (`jaxmvd.geometry.triangulate_relative`). The range is also where refined depth is
    clipped to."""
    if scale_free:
        tri, scale = triangulate_relative(flows, K, rel_poses, RELATIVE_DEPTH_RANGE, flow_valid)
        depth_range = jnp.stack([RELATIVE_DEPTH_RANGE[0] * scale, RELATIVE_DEPTH_RANGE[1] * scale], axis=-1)
        return tri, depth_range
    tri = triangulate(flows, K, rel_poses, DEPTH_RANGE, flow_valid)
    return tri, jnp.broadcast_to(jnp.asarray(DEPTH_RANGE, tri.depth.dtype), tri.depth.shape[:-2] + (2,))


def gate_mask(tri_depth, residual, sqrt_hessian, tau):
    """Where the triangulation's own first-order relative depth error residual / (sqrt_hessian *
    depth) is at most tau (tau 0: nowhere). Scale-free: residual and depth both scale with s."""
    # Guard: no depth (tri 0) or no parallax (sqrt_h 0) gives no error estimate; never kept.
    estimable = (tri_depth > 0) & (sqrt_hessian > 0)
    rel_error = residual / jnp.where(estimable, sqrt_hessian * tri_depth, 1.0)
    return estimable & (rel_error <= tau) & (tau > 0)


def keep_triangulation(out: dict, tau) -> dict:
    """A refiner's outputs with the refined depth (the last IRM step) replaced by the
    triangulated one wherever `gate_mask` holds (tau 0: nothing kept); the pixels kept are
    `kept_triangulation`. The network's sigma stays: it ranks and is calibrated after the gate.
    jnp; works on batched (`make_refiner`) and unbatched (predictor) outputs alike."""
    tri = jnp.asarray(out["tri_depth"])
    kept = gate_mask(tri, jnp.asarray(out["residual"]), jnp.asarray(out["sqrt_hessian"]), tau)
    depth = jnp.asarray(out["depth"])
    depth = depth.at[-1].set(jnp.where(kept, tri, depth[-1]))
    return {**out, "depth": depth, "kept_triangulation": kept}


def triangulation_error(tri_depth, residual, sqrt_hessian):
    """The triangulation's own first-order depth error residual / sqrt_hessian (metres), at most
    the triangulated depth (a relative error of 1); 0 where there is no triangulated depth."""
    tri = jnp.maximum(jnp.asarray(tri_depth), 0.0)
    sqrt_h = jnp.asarray(sqrt_hessian)
    # Guard: no parallax (sqrt_h 0) says nothing about the depth: the cap, not a division by 0.
    error = jnp.where(sqrt_h > 0, jnp.asarray(residual) / jnp.where(sqrt_h > 0, sqrt_h, 1.0), jnp.inf)
    return jnp.minimum(error, tri)


def add_triangulation_error(out: dict, weight, relative) -> dict:
    """A refiner's outputs with sigma -> hypot(sigma, weight * e_tri) at every IRM step, e_tri the
    triangulation's own depth error (`triangulation_error`): where the triangulation says its
    depth is uncertain, sigma is at least that, whatever the network learnt on its training
    sources (docs/results/transfer.md). The log-scale keeps its units (relative to the depth,
    already clipped, as `sigma_metres` reads it, or metric); weight 0 leaves it as it is. jnp;
    `weight` and `relative` may be traced. Batched and unbatched outputs alike."""
    e = weight * triangulation_error(out["tri_depth"], out["residual"], out["sqrt_hessian"])[None]
    depth, log_scale = jnp.asarray(out["depth"]), jnp.asarray(out["log_scale"])
    scale = jnp.exp(log_scale)
    sigma = jnp.hypot(jnp.where(relative, scale * depth, scale), e)
    # Guard: an underflowed sigma with no triangulation term would give log 0 = -inf (and the
    # clipped depth is > 0, so the division is safe).
    sigma = jnp.maximum(jnp.where(relative, sigma / depth, sigma), jnp.finfo(jnp.float32).tiny)
    return {**out, "log_scale": jnp.where(weight > 0, jnp.log(sigma), log_scale).astype(log_scale.dtype)}


def inference_outputs(out: dict, post: dict) -> dict:
    """A refiner's outputs after the inference-only steps, in jnp (inside the jitted program):
    the depth of every IRM step clipped to the keyframe's depth range (the linear head may go
    negative or huge), the triangulation gate (`keep_triangulation`, post["keep_triangulation"]
    0: off), the triangulation's error in sigma (`add_triangulation_error`,
    post["triangulation_sigma"] 0: off), then the post-hoc sigma scale (post["sigma_scale"]); a
    keyframe with less than MIN_TRIANGULATED of its pixels triangulated gets sigma at least the
    depth range's width at every pixel, and `sigma_unknown` [..., H, W] says where. The depth
    range is [..., 2] per keyframe; depth [K+1, ..., H, W]."""
    # [..., 2] -> [1, ..., 1, 1] against depth [K+1, ..., H, W]
    lo, hi = (jnp.expand_dims(out["depth_range"][..., i], (0, -2, -1)) for i in (0, 1))
    out = {**out, "depth": jnp.clip(out["depth"], lo, hi)}
    out = keep_triangulation(out, post["keep_triangulation"])
    out = add_triangulation_error(out, post["triangulation_sigma"], post["sigma_relative"])
    log_scale = out["log_scale"]
    log_scale = log_scale + jnp.log(post["sigma_scale"]).astype(log_scale.dtype)
    # Where nothing was triangulated the DRN's depth is a guess from one image and its sigma was
    # learnt where a triangulation was there to refine (a static camera got 90-99 % of its pixels
    # "sure"): sigma says "unknown", at least the width of the depth range.
    tri = jnp.asarray(out["tri_depth"])
    unknown = jnp.mean(tri > 0, axis=(-2, -1), keepdims=True) < MIN_TRIANGULATED  # [..., 1, 1]
    width = hi - lo
    # (the clipped depth is >= lo > 0)
    floor = jnp.where(post["sigma_relative"], jnp.log(width / out["depth"]), jnp.log(width))
    log_scale = jnp.where(unknown[None], jnp.maximum(log_scale, floor.astype(log_scale.dtype)), log_scale)
    return {**out, "log_scale": log_scale, "sigma_unknown": jnp.broadcast_to(unknown, tri.shape)}


def post_settings(keep_triangulation: float = 0.0, triangulation_sigma: float = 0.0,
                  sigma_relative: bool = True, sigma_scale: float = 1.0) -> dict:
    """The inference-only settings of `inference_outputs`, as the arrays the jitted refiners
    take (traced: changing them compiles nothing)."""
    check_gate(keep_triangulation)
    check_gate(triangulation_sigma, "triangulation_sigma")
    if not 0.0 < sigma_scale < float("inf"):
        raise ValueError(f"sigma_scale={sigma_scale!r}: use a finite number > 0")
    return {"keep_triangulation": np.float32(keep_triangulation),
            "triangulation_sigma": np.float32(triangulation_sigma),
            "sigma_relative": np.bool_(sigma_relative), "sigma_scale": np.float32(sigma_scale)}


def drn_inputs(sample: dict, triangulation: Triangulation, normals) -> dict:
    """DRN inputs of (batched) samples: a dict of arrays

    image [..., H, W, 3] in [0, 1] (the keyframe), normals [..., H, W, 3], tri_depth
    [..., H, W, 1] (metres, 0 = none), confidence [..., H, W, 2] (residual, sqrt Hessian; raw,
    as the reference), and gt_depth [..., H, W] when the sample has it.
    """
    images = sample["images"]
    out = {
        "image": images[..., 0, :, :, :] / 255.0,
        "normals": normals,
        "tri_depth": triangulation.depth[..., None],
        "confidence": jnp.stack([triangulation.residual, triangulation.sqrt_hessian], axis=-1),
    }
    if "gt_depth" in sample:
        out["gt_depth"] = sample["gt_depth"]
    return out


_triangulate = jax.jit(triangulate_keyframe, static_argnames="scale_free")


def triangulate_sample(sample: dict, flows, flow_valid, scale_free: bool = False) -> Triangulation:
    """Triangulation [H, W] of one sample from its flows [V, H, W, 2] and validity [V, H, W]
    (`triangulate_keyframe`: the metric or, with `scale_free`, the relative depth gate)."""
    tri, _ = _triangulate(jnp.asarray(flows), jnp.asarray(sample["K"]), jnp.asarray(sample["rel_poses"]),
                          jnp.asarray(flow_valid), scale_free=scale_free)
    return tri


def _refine_fn(model, normal_source: str, normal_network):
    """Traceable triangulation -> normals -> DRN of a batch (see `make_refiner`)."""

    scale_free = is_scale_free(model.depth_scale)

    def refine(variables, images, flows, flow_valid, K, rel_poses, gt_depth, post):
        tri, depth_range = triangulate_keyframe(flows, K, rel_poses, flow_valid, scale_free)
        image = images[:, 0] / 255.0
        normals = keyframe_normals(normal_source, image, tri.depth, K, gt_depth, normal_network)
        x = drn_inputs({"images": images}, tri, normals)
        return refine_inputs(model, variables, x, depth_range, post)

    return refine


def refine_inputs(model, variables, x: dict, depth_range, post: dict) -> dict:
    """The DRN (evaluation mode) on `drn_inputs` x of a batch, then `inference_outputs`: the
    second half of a refiner, for inputs triangulated elsewhere (e.g. cached). Traceable."""
    out = model.apply(variables, x["image"], x["normals"], x["tri_depth"], x["confidence"])
    conf = x["confidence"]
    out = {"tri_depth": x["tri_depth"][..., 0], "residual": conf[..., 0], "sqrt_hessian": conf[..., 1],
           "normals": x["normals"], "depth": out["depth"][..., 0], "log_scale": out["log_scale"][..., 0],
           "irm_cost": out["irm_cost"], "irm_converged": out["irm_converged"],
           "log_correction": out["log_correction"], "depth_range": depth_range}
    return inference_outputs(out, post)


def ensemble_outputs(outs: list[dict], relative: list[bool]) -> dict[str, Any]:
    """Combine the outputs of a deep ensemble's members (Lakshminarayanan et al., 2017) run on
    the same flows: `make_refiner` dicts (or unbatched ones), `relative[i]` True where member
    i's log-scale is that of the relative error (sigma / depth).

    depth (every IRM step) is the members' mean (each already clipped to its keyframe's depth
    range by its refiner); log_scale is the log of a metric Laplace scale b whose
    variance is the mixture's, 2 b^2 = mean_i 2 b_i^2 + var_i d_i, so that members that disagree
    (the epistemic part) raise it. The result's log-scale is metric (sigma_relative=False).
    Everything else is the first member's (the same flows give the same triangulation), except
    irm_cost and log_correction (the members' means) and irm_converged (their conjunction).
    """
    if len(outs) < 2 or len(outs) != len(relative):
        raise ValueError(f"an ensemble needs at least 2 members, each with its flag; got {len(outs)}, "
                         f"{len(relative)}")
    if len({o["depth"].shape for o in outs}) != 1:
        steps = [o["depth"].shape[0] - 1 for o in outs]
        raise ValueError(f"ensemble members differ in their IRM steps: {steps}")
    depths = np.stack([np.asarray(o["depth"]) for o in outs])
    scales = np.stack([sigma_metres(o["log_scale"], d, rel) for o, d, rel in zip(outs, depths, relative)])
    variance = np.mean(2.0 * np.square(scales), axis=0) + np.var(depths, axis=0)
    out = dict(outs[0])
    out["depth"] = np.mean(depths, axis=0)
    # Guard: e^u can underflow to 0 in float32; a zero variance would give log 0 = -inf.
    out["log_scale"] = 0.5 * np.log(np.maximum(variance / 2.0, np.finfo(np.float32).tiny))
    out["irm_cost"] = np.mean(np.stack([o["irm_cost"] for o in outs]), axis=0)
    out["irm_converged"] = np.all(np.stack([o["irm_converged"] for o in outs]), axis=0)
    if all("log_correction" in o for o in outs):
        out["log_correction"] = np.mean(np.stack([o["log_correction"] for o in outs]), axis=0)
    return out


def make_ensemble_refiner(members):
    """A refiner for the deep ensemble of (refine, sigma_relative) pairs (`refine` from
    `make_refiner`), combined by `ensemble_outputs`; its log-scale is metric."""
    if len(members) < 2:
        raise ValueError(f"an ensemble needs at least 2 members, got {len(members)}")

    def run(images, flows, flow_valid, K, rel_poses, gt_depth=None) -> dict[str, Any]:
        outs = [refine(images, flows, flow_valid, K, rel_poses, gt_depth) for refine, _ in members]
        return ensemble_outputs(outs, [rel for _, rel in members])

    return run


def _host_outputs(out: dict, post: dict) -> dict[str, Any]:
    """A jitted refiner's outputs as NumPy; `kept_triangulation` only where the gate is on."""
    out = {k: np.asarray(v) for k, v in out.items()}
    if not post["keep_triangulation"]:
        out.pop("kept_triangulation")
    return out


def make_keyframe_predictor(model, variables, raft, flip: bool = False, normal_source: str = "tri_depth",
                            normal_network=None, post: dict | None = None):
    """One jitted function for a whole keyframe with RAFT flow: the V views' flows in one RAFT
    call sharing the keyframe's encodings (`RaftFlow`), triangulation, normals and the DRN.

    predict(images [V+1, H, W, 3] in [0, 255], K [3, 3], rel_poses [V, 4, 4]) -> the dict of
    `make_refiner` without the batch axis, plus flows [V, H, W, 2]. `post` are the inference-only
    settings (`post_settings(...)`; default: none). `predict.jitted` is the jitted function of
    (drn_variables, raft_variables, images, K, rel_poses, post, view_valid=None) (for benchmarks
    and export; view_valid [V] bool leaves views out of the triangulation).
    """
    if normal_source == "gt_depth":
        raise ValueError("the whole-keyframe predictor has no GT depth; use another normal source")
    refine = _refine_fn(model, normal_source, normal_network)
    post = post or post_settings()

    @jax.jit
    def jitted(variables, raft_variables, images, K, rel_poses, post, view_valid=None):
        flows = raft.flows(raft_variables, images, flip=flip)
        valid = jnp.ones(flows.shape[:-1], bool)
        if view_valid is not None:  # [V]: views left out of the triangulation (too little parallax)
            valid = valid & view_valid[:, None, None]
        out = refine(variables, images[None], flows[None], valid[None], K[None], rel_poses[None], None, post)
        # Drop the batch axis: it follows the IRM-step axis in depth, log_scale and irm_cost.
        out = {k: v[:, 0] if k in STEP_KEYS else v[0] for k, v in out.items()}
        return {**out, "flows": flows}

    def predict(images, K, rel_poses) -> dict[str, Any]:
        args = (jnp.asarray(x, jnp.float32) for x in (images, K, rel_poses))
        out = jitted(variables, raft.variables, *args, post)
        return _host_outputs(out, post)

    predict.jitted = jitted
    return predict


@functools.lru_cache(maxsize=16)  # Flax modules compare and hash by their fields
def _shared_refine(model, normal_source: str):
    """One jitted refine function per (DRN, normal source): the variables are arguments, so the
    members of an ensemble that share a model config share its compilations."""
    return jax.jit(_refine_fn(model, normal_source, None))


def _jitted_refine(model, normal_source: str, normal_network):
    if normal_network is not None:  # its variables are closed over: not shareable
        return jax.jit(_refine_fn(model, normal_source, normal_network))
    return _shared_refine(model, normal_source)


def make_refiner(model, variables, normal_source: str = "tri_depth", normal_network=None,
                 post: dict | None = None):
    """One jitted function for a batch of keyframes, from flows to refined depth and sigma:

    refine(images [B, V+1, H, W, 3] in [0, 255], flows [B, V, H, W, 2], flow_valid [B, V, H, W],
    K [B, 3, 3], rel_poses [B, V, 4, 4], gt_depth [B, H, W] (only for the oracle normal source
    "gt_depth")) -> dict with tri_depth, residual, sqrt_hessian [B, H, W],
    normals [B, H, W, 3], depth and log_scale [K+1, B, H, W] (every IRM step; the last is the
    refined output; depth clipped to depth_range), irm_cost [K, B, 2], irm_converged [K, B],
    log_correction [B] (the learned per-keyframe log-scale of `depth_scale="median_global"`;
    zero otherwise), depth_range [B, 2] (the triangulation's gate: metric, or relative to the
    keyframe's scale for a scale-free DRN), and kept_triangulation [B, H, W] where the gate is on.

    `post` (`post_settings`: the triangulation gate, its error in sigma, sigma's post-hoc scale)
    runs inside the same jitted program (`inference_outputs`); default: none of them.
    """

    refine = _jitted_refine(model, normal_source, normal_network)
    post = post or post_settings()

    def run(images, flows, flow_valid, K, rel_poses, gt_depth=None) -> dict[str, Any]:
        args = [jnp.asarray(x) for x in (images, flows, flow_valid, K, rel_poses)]
        gt = None if gt_depth is None or normal_source != "gt_depth" else jnp.asarray(gt_depth)
        return _host_outputs(refine(variables, *args, gt, post), post)

    # (variables, images, flows, flow_valid, K, rel_poses, gt_depth, post), batched; shared by every
    # refiner of the same model and normal source (no normal net)
    run.jitted = refine
    run.post = post
    return run
