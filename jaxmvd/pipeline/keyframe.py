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
from jaxmvd.geometry import Triangulation, triangulate
from jaxmvd.pipeline.flow import compute_flows
from jaxmvd.pipeline.normals import keyframe_normals

DEPTH_RANGE = (0.1, 10.0)  # REFERENCE §2.3: triangulated depths outside it are dropped
STEP_KEYS = ("depth", "log_scale", "irm_cost", "irm_converged")  # outputs with a leading IRM-step axis


def keyframe_samples(seq, pairs, size, flow: str | None = None, raft=None, progress: bool = True,
                     desc: str | None = None):
    """Yield (sample, flows [V, H, W, 2], valid [V, H, W]) of every (keyframe, views) pair of a
    sequence at the working size (`build_sample`, then the flow source `flow`); flows and valid
    are None where `flow` is None (the samples alone are needed)."""
    desc = desc or f"{seq.root.name} {flow or 'keyframes'}"
    for ref, views in tqdm(pairs, desc=desc, disable=not progress, leave=False):
        sample = build_sample(seq, ref, views, size)
        if flow is None:
            yield sample, None, None
        else:
            yield (sample, *compute_flows(sample, flow, raft))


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


def keep_triangulation(out: dict, tau: float) -> dict:
    """A refiner's outputs with the refined depth (the last IRM step) replaced by the
    triangulated one wherever the triangulation's own first-order relative depth error,
    residual / (sqrt_hessian * depth), is at most `tau` (0: nothing kept); the pixels kept are
    `kept_triangulation`. The network's sigma stays: it ranks and is calibrated after the gate.

    Works on batched (`make_refiner`) and unbatched (predictor) outputs alike."""
    tri, residual, sqrt_h = (np.asarray(out[k]) for k in ("tri_depth", "residual", "sqrt_hessian"))
    # Guard: no depth (tri 0) or no parallax (sqrt_h 0) gives no error estimate; never kept.
    estimable = (tri > 0) & (sqrt_h > 0)
    rel_error = residual / np.where(estimable, sqrt_h * tri, 1.0)
    kept = estimable & (rel_error <= tau) & (tau > 0)
    depth = np.array(out["depth"], copy=True)
    depth[-1] = np.where(kept, tri, depth[-1])
    return {**out, "depth": depth, "kept_triangulation": kept}


def triangulation_error(tri_depth, residual, sqrt_hessian):
    """The triangulation's own first-order depth error residual / sqrt_hessian (metres), at most
    the triangulated depth (a relative error of 1); 0 where there is no triangulated depth."""
    tri = np.maximum(np.asarray(tri_depth), 0.0)
    sqrt_h = np.asarray(sqrt_hessian)
    # Guard: no parallax (sqrt_h 0) says nothing about the depth: the cap, not a division by 0.
    error = np.where(sqrt_h > 0, np.asarray(residual) / np.where(sqrt_h > 0, sqrt_h, 1.0), np.inf)
    return np.minimum(error, tri)


def add_triangulation_error(out: dict, weight: float, relative: bool) -> dict:
    """A refiner's outputs with sigma -> hypot(sigma, weight * e_tri) at every IRM step, e_tri the
    triangulation's own depth error (`triangulation_error`): where the triangulation says its
    depth is uncertain, sigma is at least that, whatever the network learnt on its training
    sources (docs/results/transfer.md). The log-scale keeps its units (relative to the clipped
    depth, as `sigma_metres` reads it, or metric). Batched and unbatched outputs alike."""
    e = weight * triangulation_error(out["tri_depth"], out["residual"], out["sqrt_hessian"])
    depth = np.clip(np.asarray(out["depth"]), *DEPTH_RANGE)
    sigma = np.hypot(sigma_metres(np.asarray(out["log_scale"]), depth, relative), e)
    # Guard: an underflowed sigma with no triangulation term would give log 0 = -inf.
    sigma = np.maximum(sigma / depth if relative else sigma, np.finfo(np.float32).tiny)
    return {**out, "log_scale": np.log(sigma).astype(np.float32)}


def triangulation_outputs(out: dict, tau: float, sigma_weight: float, relative: bool) -> dict:
    """The refiner's outputs after the inference-only steps on the triangulation: the gate
    (`keep_triangulation`, tau 0: off), then its error in sigma (`add_triangulation_error`, weight 0: off)."""
    if tau:
        out = keep_triangulation(out, tau)
    if sigma_weight:
        out = add_triangulation_error(out, sigma_weight, relative)
    return out


def with_triangulation_outputs(refine, tau: float, sigma_weight: float = 0.0, relative: bool = True):
    """`refine` (a refiner) followed by `triangulation_outputs(., tau, sigma_weight, relative)`;
    `refine` itself when both are 0."""
    if not (tau or sigma_weight):
        return refine

    def run(*args, **kwargs):
        return triangulation_outputs(refine(*args, **kwargs), tau, sigma_weight, relative)

    run.jitted = refine.jitted
    return run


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


_triangulate = jax.jit(triangulate, static_argnames="depth_range")


def triangulate_sample(sample: dict, flows, flow_valid) -> Triangulation:
    """Triangulation [H, W] of one sample from its flows [V, H, W, 2] and validity [V, H, W]."""
    return _triangulate(jnp.asarray(flows), jnp.asarray(sample["K"]), jnp.asarray(sample["rel_poses"]),
                        depth_range=DEPTH_RANGE, flow_valid=jnp.asarray(flow_valid))


def _refine_fn(model, normal_source: str, normal_network):
    """Traceable triangulation -> normals -> DRN of a batch (see `make_refiner`)."""

    def refine(variables, images, flows, flow_valid, K, rel_poses, gt_depth):
        tri = triangulate(flows, K, rel_poses, DEPTH_RANGE, flow_valid)
        image = images[:, 0] / 255.0
        normals = keyframe_normals(normal_source, image, tri.depth, K, gt_depth, normal_network)
        x = drn_inputs({"images": images}, tri, normals)
        out = model.apply(variables, x["image"], x["normals"], x["tri_depth"], x["confidence"])
        return {"tri_depth": tri.depth, "residual": tri.residual, "sqrt_hessian": tri.sqrt_hessian,
                "normals": normals, "depth": out["depth"][..., 0], "log_scale": out["log_scale"][..., 0],
                "irm_cost": out["irm_cost"], "irm_converged": out["irm_converged"],
                "log_correction": out["log_correction"]}

    return refine


def ensemble_outputs(outs: list[dict], relative: list[bool]) -> dict[str, Any]:
    """Combine the outputs of a deep ensemble's members (Lakshminarayanan et al., 2017) run on
    the same flows: `make_refiner` dicts (or unbatched ones), `relative[i]` True where member
    i's log-scale is that of the relative error (sigma / depth).

    depth (every IRM step) is the members' mean, each first clipped to DEPTH_RANGE as
    evaluation clips one model's depth; log_scale is the log of a metric Laplace scale b whose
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
    depths = np.stack([np.clip(o["depth"], *DEPTH_RANGE) for o in outs])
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


def make_keyframe_predictor(model, variables, raft, flip: bool = False, normal_source: str = "tri_depth",
                            normal_network=None):
    """One jitted function for a whole keyframe with RAFT flow: the V views' flows in one RAFT
    call sharing the keyframe's encodings (`RaftFlow`), triangulation, normals and the DRN.

    predict(images [V+1, H, W, 3] in [0, 255], K [3, 3], rel_poses [V, 4, 4]) -> the dict of
    `make_refiner` without the batch axis, plus flows [V, H, W, 2]. `predict.jitted` is the
    jitted function of (drn_variables, raft_variables, images, K, rel_poses) (for benchmarks).
    """
    if normal_source == "gt_depth":
        raise ValueError("the whole-keyframe predictor has no GT depth; use another normal source")
    refine = _refine_fn(model, normal_source, normal_network)

    @jax.jit
    def jitted(variables, raft_variables, images, K, rel_poses):
        flows = raft.flows(raft_variables, images, flip=flip)
        valid = jnp.ones(flows.shape[:-1], bool)
        out = refine(variables, images[None], flows[None], valid[None], K[None], rel_poses[None], None)
        # Drop the batch axis: it follows the IRM-step axis in depth, log_scale and irm_cost.
        out = {k: v[:, 0] if k in STEP_KEYS else v[0] for k, v in out.items()}
        return {**out, "flows": flows}

    def predict(images, K, rel_poses) -> dict[str, Any]:
        args = (jnp.asarray(x, jnp.float32) for x in (images, K, rel_poses))
        out = jitted(variables, raft.variables, *args)
        return {k: np.asarray(v) for k, v in out.items()}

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


def make_refiner(model, variables, normal_source: str = "tri_depth", normal_network=None):
    """One jitted function for a batch of keyframes:

    refine(images [B, V+1, H, W, 3] in [0, 255], flows [B, V, H, W, 2], flow_valid [B, V, H, W],
    K [B, 3, 3], rel_poses [B, V, 4, 4], gt_depth [B, H, W] (only for the oracle normal source
    "gt_depth")) -> dict with tri_depth, residual, sqrt_hessian [B, H, W],
    normals [B, H, W, 3], depth and log_scale [K+1, B, H, W] (every IRM step; the last is the
    refined output), irm_cost [K, B, 2], irm_converged [K, B], log_correction [B] (the learned
    per-keyframe log-scale of `depth_scale="median_global"`; zero otherwise).
    """

    refine = _jitted_refine(model, normal_source, normal_network)

    def run(images, flows, flow_valid, K, rel_poses, gt_depth=None) -> dict[str, Any]:
        args = [jnp.asarray(x) for x in (images, flows, flow_valid, K, rel_poses)]
        gt = None if gt_depth is None or normal_source != "gt_depth" else jnp.asarray(gt_depth)
        out = refine(variables, *args, gt)
        return {k: np.asarray(v) for k, v in out.items()}

    run.jitted = refine  # (variables, images, flows, flow_valid, K, rel_poses, gt_depth), batched;
    return run           # shared by every refiner of the same model and normal source (no normal net)
